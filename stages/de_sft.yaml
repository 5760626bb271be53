# Stage 1: domain-expert SFT (paper section 3.2). `motvla fit --config stages/de_sft.yaml`
# Embedded default: debug preset (random frozen generalist), data from `motvla data default`, CPU.
# For real weights set model.generalist_dir / model.bagel_dir (local directories) and model.preset: null.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_steps: 1500
  val_check_interval: 500
  check_val_every_n_epoch: null
  limit_val_batches: 40
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  accumulate_grad_batches: 1
  log_every_n_steps: 10
  default_root_dir: runs/de_sft
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: de_sft
      save_dir: runs/de_sft
      offline: true  # set false (and `wandb login`) to sync to an account
  plugins:
    - class_path: motvla.train.checkpointing.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/de_sft/checkpoints
        filename: "step{step:06d}"
        auto_insert_metric_name: false
        every_n_train_steps: 250
        save_last: true
        save_top_k: -1
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: motvla.train.callbacks.reasoning_metrics.ReasoningMetrics
    - class_path: motvla.train.callbacks.predictions.PredictionWriter  # `motvla predict` output
      init_args:
        output: predictions.jsonl
    - class_path: motvla.train.callbacks.output_lock.OutputDirLock  # one run per checkpoint directory
    - class_path: motvla.train.callbacks.preemption.CheckpointOnSigterm  # SIGTERM saves last.ckpt first
model:
  class_path: motvla.train.de_sft.DomainExpertSFT
  init_args:
    preset: debug
    variant: expert
    # The fast-reasoning state token (motvla.model.state): the Panda's robot state (qpos 9 + qvel 9 + TCP
    # pose 7) as one expert-side token. Set to 0 (here and data.state_dim) for the paper's image-only expert.
    model_overrides: {state_dim: 25}
    lr: 1.0e-3
    warmup_steps: 100
    min_lr_ratio: 0.1
data:
  class_path: motvla.data.VQADataModule
  init_args:
    train:
      - {shards: data/default/maniskill/PickCube-v1/vqa/train, weight: 1.0}
      - {shards: data/default/maniskill/StackCube-v1/vqa/train, weight: 1.0}
      - {shards: data/default/shapes/train, weight: 1.0}
    val:
      - {shards: data/default/maniskill/PickCube-v1/vqa/val, name: robot/PickCube-v1}
      - {shards: data/default/maniskill/StackCube-v1/vqa/val, name: robot/StackCube-v1}
      - {shards: data/default/maniskill/PickCube-v1/vqa/val_alt, name: robot_alt_prompt/PickCube-v1}
      - {shards: data/default/maniskill/StackCube-v1/vqa/val_alt, name: robot_alt_prompt/StackCube-v1}
      - {shards: data/default/shapes/val, name: shapes}
    # image_size, num_image_tokens, num_queries, state_dim and prompt_format belong to the model: the data module
    # takes them from it (a BAGEL base: 378 px, 729 image tokens, prompt format bagel), so they are not repeated.
    batch_size: 16
    val_batch_size: 32
    num_workers: 2
    samples_per_epoch: 8000
