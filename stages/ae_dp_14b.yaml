# Stage 2 at the paper's scale: the action expert over MoTVLA-14B's h^DE (stages/de_sft_14b.yaml), the paper's
# visual setting, on 8 GPUs per node under DDP (the DiT is small; the 14B backbone never enters the training
# loop: h^DE comes from a feature cache written once, on every GPU in parallel):
#   torchrun --nproc-per-node 8 -m motvla.cli data cache-features \
#     --checkpoint runs/de_sft_14b/checkpoints/last.ckpt --shards data/default/maniskill/PickCube-v1/episodes/train \
#     --out runs/features_14b/PickCube-v1/train          (the same for episodes/val -> .../val)
#   motvla plan --config stages/ae_dp_14b.yaml --gpus 8 --preset 7b
#   motvla fit --config stages/ae_dp_14b.yaml [--trainer.num_nodes N]
# The rollout callback reasons with the whole 14B backbone on rank 0 (bf16, about 30 GB of one GPU).
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy:
    class_path: lightning.pytorch.strategies.DDPStrategy
    init_args:
      broadcast_buffers: false
  precision: bf16-mixed
  max_steps: 6000
  val_check_interval: 1000
  check_val_every_n_epoch: null
  limit_val_batches: 8
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  log_every_n_steps: 20
  default_root_dir: runs/ae_dp_14b
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: ae_dp_14b
      save_dir: runs/ae_dp_14b
      offline: true  # set false (and `wandb login`) to sync to an account
  plugins:
    - class_path: motvla.train.checkpointing.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/ae_dp_14b/checkpoints
        filename: "step{step:06d}"
        auto_insert_metric_name: false
        every_n_train_steps: 500
        save_last: true
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: motvla.train.callbacks.rollout.RolloutEvaluation
      init_args:
        num_episodes: 10
        every_n_validations: 0  # only at the end of fit; `motvla evaluate` runs the 50-seed figure
        video_episodes: 1
    - class_path: motvla.train.callbacks.predictions.PredictionWriter  # `motvla predict` output
      init_args:
        output: predictions.jsonl
    - class_path: motvla.train.callbacks.output_lock.OutputDirLock  # one run per checkpoint directory
    - class_path: motvla.train.callbacks.preemption.CheckpointOnSigterm  # SIGTERM saves last.ckpt first
model:
  class_path: motvla.train.ae_dp.ActionExpertDP
  init_args:
    backbone_ckpt: runs/de_sft_14b/checkpoints/last.ckpt
    hde: cache
    expert:
      use_images: true
      image_encoder: keypoints  # spatial softmax: where things are (the grid encoder averages it away)
      width: 128
      depth: 4
      heads: 4
    num_train_timesteps: 100
    beta_schedule: squaredcos_cap_v2
    prediction_type: epsilon
    sampler: ddim
    num_inference_steps: 10
    lr: 3.0e-4
    warmup_steps: 200
    aux_weight: 1.0  # training only: the visual tokens also predict the object poses (data.aux_keys)
    random_shift: 3  # +-3 px per training window (diffusion policy's random crop)
data:
  class_path: motvla.data.EpisodeDataModule
  init_args:
    train: runs/features_14b/PickCube-v1/train
    val: runs/features_14b/PickCube-v1/val
    obs_horizon: 5
    action_horizon: 16
    use_rgb: true
    use_hde: true
    state_keys: [state, extra]  # the robot + what ManiSkill's image modes give beside the frames (PickCube: its goal, hidden from cameras)
    prompt_choice: first
    aux_keys: [privileged]  # the aux loss's target; never an input of the policy
    batch_size: 64  # per GPU
    num_workers: 1
    samples_per_epoch: 16384
