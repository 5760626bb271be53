# Stage 2, quick-validation variant: the action expert conditioned on h^DE from the feature cache and a state
# vector that adds the simulator's privileged object poses to the robot state (no image window), for checking
# the whole loop on CPU in minutes. `motvla fit --config stages/ae_dp_privileged.yaml`
# Needs: stage 1 (`motvla fit --config stages/de_sft.yaml`) and its feature cache:
#   motvla data cache-features --checkpoint runs/de_sft/checkpoints/last.ckpt \
#     --shards data/default/maniskill/PickCube-v1/episodes/train --out runs/features/PickCube-v1/train
#   (the same for episodes/val -> runs/features/PickCube-v1/val)
# The paper's visual setting is stages/ae_dp.yaml.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: 32-true  # bf16 autocast is 2-4x slower than fp32 for this small DiT on CPU (measured)
  max_steps: 4000
  val_check_interval: 1000
  check_val_every_n_epoch: null
  limit_val_batches: 8
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  log_every_n_steps: 20
  default_root_dir: runs/ae_dp_privileged
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: ae_dp_privileged
      save_dir: runs/ae_dp_privileged
      offline: true  # set false (and `wandb login`) to sync to an account
  plugins:
    - class_path: motvla.train.checkpointing.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/ae_dp_privileged/checkpoints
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
        num_episodes: 20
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
    backbone_ckpt: runs/de_sft/checkpoints/last.ckpt
    hde: cache
    expert:
      use_images: false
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
data:
  class_path: motvla.data.EpisodeDataModule
  init_args:
    train: runs/features/PickCube-v1/train
    val: runs/features/PickCube-v1/val
    obs_horizon: 5
    action_horizon: 16
    use_rgb: false
    use_hde: true
    state_keys: [state, privileged]
    prompt_choice: first
    batch_size: 64
    num_workers: 0  # no images: the windows are cut in ~7 ms per batch, a worker process only competes for the 2 cores
    samples_per_epoch: 16384
