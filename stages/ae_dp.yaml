# Stage 2: the action expert's diffusion policy (paper section 3.2, Algorithm 1), the paper's visual setting:
# the DiT sees the last 5 camera frames, the robot state of those frames and h^DE of the current frame.
# `motvla fit --config stages/ae_dp.yaml`
# Needs stage 1 (`motvla fit --config stages/de_sft.yaml` -> runs/de_sft/checkpoints/last.ckpt) and its h^DE
# feature cache of the episodes (written once; the episodes keep their frames):
#   motvla data cache-features --checkpoint runs/de_sft/checkpoints/last.ckpt \
#     --shards data/default/maniskill/PickCube-v1/episodes/train --out runs/features/PickCube-v1/train
#   (the same for episodes/val -> runs/features/PickCube-v1/val)
# To reason online instead (the backbone in the training loop, every prompt paraphrase): model.hde: online,
# data.use_hde: false, data.prompt_choice: random, data.train/val: the episode directories. On this CPU that is
# ~2x slower per step at the debug preset (the backbone's 152k-token head decides h^DE's mask).
# stages/ae_dp_privileged.yaml adds the object poses to the state and drops the frames: a quick CPU check.
# This recipe (keypoint encoder, +-3 px shifts, the aux object-pose loss) reached 0.69 [0.59, 0.77] on 100 unseen
# PickCube seeds after 60 min on 2 CPU cores (3,354 steps; docs/visual_policy.md, "Closed-loop success"), and in a second run 0.72 [0.63, 0.80]
# unseen and 0.98 [0.90, 1.00] on its 54 training seeds at 5,000 steps (59 min, no rollouts during fit).
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: 32-true  # bf16 autocast is 2-4x slower than fp32 for this small DiT on CPU (measured); use bf16-mixed on GPU
  max_steps: 6000
  val_check_interval: 1000
  check_val_every_n_epoch: null
  limit_val_batches: 8
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  log_every_n_steps: 20
  default_root_dir: runs/ae_dp
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: ae_dp
      save_dir: runs/ae_dp
      offline: true  # set false (and `wandb login`) to sync to an account
  plugins:
    - class_path: motvla.train.checkpointing.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/ae_dp/checkpoints
        filename: "step{step:06d}"
        auto_insert_metric_name: false
        every_n_train_steps: 500
        save_last: true
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: motvla.train.callbacks.rollout.RolloutEvaluation  # the learning curve: <run>/rollout_curve.{jsonl,png}
      init_args:
        num_episodes: 10
        every_n_validations: 2  # unseen seeds every 2,000 steps (about 1.7 min each here)
        video_episodes: 1
    - class_path: motvla.train.callbacks.rollout.RolloutEvaluation  # ... and on the demos' own seeds: rollout_curve_train
      init_args:
        num_episodes: 10
        seed_start: 0
        training_seeds: true
        tag: train
        every_n_validations: 2
        video_episodes: 0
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
    train: runs/features/PickCube-v1/train
    val: runs/features/PickCube-v1/val
    obs_horizon: 5
    action_horizon: 16
    use_rgb: true
    use_hde: true
    state_keys: [state, extra]  # the robot + what ManiSkill's image modes give beside the frames (PickCube: its goal, hidden from cameras)
    prompt_choice: first
    aux_keys: [privileged]  # the aux loss's target; never an input of the policy
    batch_size: 64
    num_workers: 1
    samples_per_epoch: 16384
