# Stage 1 at the paper's scale: MoTVLA-14B (BAGEL-7B-MoT's understanding model: Qwen2.5-7B dimensions + QK-norm,
# SigLIP so400m at 378 px; the `7b` preset's shapes), domain expert mirrored from the generalist, trained on
# 8 GPUs per node under DeepSpeed ZeRO-3 in bf16 with activation checkpointing; the frozen generalist holds no
# gradient and no optimizer state.
#   export MOTVLA_BAGEL_DIR=/models/BAGEL-7B-MoT        # a local directory (nothing is downloaded)
#   motvla plan --config stages/de_sft_14b.yaml --gpus 8 --preset 7b      # per-GPU memory before launching
#   motvla fit --config stages/de_sft_14b.yaml [--trainer.num_nodes 4]    # (scripts/slurm_fit.sbatch on SLURM)
# From Qwen2.5-7B-Instruct + SigLIP instead: model.bagel_dir: null, model.generalist_dir: <dir>,
# model.vision_dir: <dir>. Other strategies: a second --config configs/strategy/<name>.yaml (fsdp2,
# deepspeed_zero3_offload for one GPU). Checkpoints are sharded directories (runs/de_sft_14b/checkpoints/
# last.ckpt/); `motvla export --checkpoint <dir> --out <dir>` consolidates one into a save_pretrained directory.
seed_everything: 0
trainer:
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy:
    class_path: motvla.train.strategies.DeepSpeedStrategy
    init_args:
      config: configs/deepspeed/zero3.json
      exclude_frozen_parameters: true  # the generalist is rebuilt from bagel_dir: ~28 GB less per checkpoint
  precision: bf16-mixed
  max_steps: 1500
  val_check_interval: 500
  check_val_every_n_epoch: null
  limit_val_batches: 40
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  accumulate_grad_batches: 1
  log_every_n_steps: 10
  default_root_dir: runs/de_sft_14b
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: motvla
      group: default
      job_type: de_sft_14b
      save_dir: runs/de_sft_14b
      offline: true  # set false (and `wandb login`) to sync to an account
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/de_sft_14b/checkpoints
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
    preset: null
    bagel_dir: ${oc.env:MOTVLA_BAGEL_DIR}
    variant: expert
    activation_checkpointing: true
    # The fast-reasoning state token (motvla.model.state): the Panda's robot state (qpos 9 + qvel 9 + TCP
    # pose 7) as one expert-side token. Set to 0 (here and data.state_dim) for the paper's image-only expert.
    model_overrides: {state_dim: 25}
    lr: 1.0e-4  # BAGEL's fine-tuning rate scale for a 7B-wide expert (the debug preset's 1e-3 is for a random tiny one)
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
    batch_size: 4  # per GPU
    val_batch_size: 8
    max_tokens: 1024
    num_workers: 2
    samples_per_epoch: 8000
