# Stage 2, the plain diffusion-policy baseline (the paper's "DP" column) of stages/ae_dp_privileged.yaml: the same
# file with no reasoning conditioning (no h^DE, no backbone), trained on the demos directly with the same budget.
# `motvla fit --config stages/ae_dp_privileged_dp.yaml`; needs only `motvla data default`. Compare with
# `motvla evaluate ... --out` of each and `motvla table --results '{MoTVLA: DIR, DP: DIR}'`.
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
  default_root_dir: runs/ae_dp_privileged_dp
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: ae_dp_privileged_dp
      save_dir: runs/ae_dp_privileged_dp
      offline: true  # set false (and `wandb login`) to sync to an account
  plugins:
    - class_path: motvla.train.checkpointing.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/ae_dp_privileged_dp/checkpoints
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
    backbone_ckpt: null
    hde: none  # no reasoning conditioning: the only difference from ae_dp_privileged.yaml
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
    train: data/default/maniskill/PickCube-v1/episodes/train
    val: data/default/maniskill/PickCube-v1/episodes/val
    obs_horizon: 5
    action_horizon: 16
    use_rgb: false
    use_hde: false
    state_keys: [state, privileged]
    prompt_choice: first
    batch_size: 64
    num_workers: 0  # no images: the windows are cut in ~7 ms per batch, a worker process only competes for the 2 cores
    samples_per_epoch: 16384
