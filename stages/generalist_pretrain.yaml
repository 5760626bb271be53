# Stage 0: generalist pre-training for small backbones. `motvla fit --config stages/generalist_pretrain.yaml`
# Trains the generalist side (language model, vision tower, connector) on general data, answers as dialogue
# (next-token loss); the domain expert is untouched and the robot motion steps are never seen. Stage 1 starts from
# its checkpoint with `--model.generalist_ckpt runs/generalist_pretrain/checkpoints/last.ckpt --model.preset null`.
# Embedded default: debug preset from scratch, data from `motvla data default`, CPU. For continued pre-training of
# a local Qwen2.5 set model.generalist_dir (and model.vision_dir) and model.preset: null.
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  precision: bf16-mixed
  max_steps: 500  # the validation curve is flat after step 500 (docs/ablations.md, "Time")
  val_check_interval: 250
  check_val_every_n_epoch: null
  limit_val_batches: 40
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  accumulate_grad_batches: 1
  log_every_n_steps: 10
  default_root_dir: runs/generalist_pretrain
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: generalist_pretrain
      save_dir: runs/generalist_pretrain
      offline: true  # set false (and `wandb login`) to sync to an account
  plugins:
    - class_path: motvla.train.checkpointing.AtomicCheckpointIO
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/generalist_pretrain/checkpoints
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
  class_path: motvla.train.generalist.GeneralistPretrain
  init_args:
    preset: debug
    lr: 1.0e-3
    warmup_steps: 100
    min_lr_ratio: 0.1
data:
  class_path: motvla.data.VQADataModule
  init_args:
    # general data only: the procedural shapes VQA and robot-scene descriptions of the demo frames (written from the
    # simulator's privileged state); never the robot motion steps (refused as training data)
    train:
      - {shards: data/default/shapes/train, weight: 1.0}
      - {shards: data/default/maniskill/PickCube-v1/scenes/train, weight: 1.0}
      - {shards: data/default/maniskill/StackCube-v1/scenes/train, weight: 1.0}
    # scored as slow reasoning (val/slow/<name>/token_acc); the motion steps are measured, never trained on
    val:
      - {shards: data/default/shapes/val, name: shapes}
      - {shards: data/default/maniskill/PickCube-v1/scenes/val, name: scenes/PickCube-v1}
      - {shards: data/default/maniskill/StackCube-v1/scenes/val, name: scenes/StackCube-v1}
      - {shards: data/default/maniskill/PickCube-v1/vqa/val, name: robot/PickCube-v1}
      - {shards: data/default/maniskill/StackCube-v1/vqa/val, name: robot/StackCube-v1}
    answer_mode: slow  # every answer as generalist dialogue (next-token targets)
    # image_size, num_image_tokens, num_queries, state_dim and prompt_format belong to the model: the data module
    # takes them from it (a BAGEL base: 378 px, 729 image tokens, prompt format bagel), so they are not repeated.
    batch_size: 16
    val_batch_size: 32
    num_workers: 2
    samples_per_epoch: 8000
