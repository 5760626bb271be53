# Data parallel: each process holds the whole model, gradients are all-reduced (NCCL on GPUs, gloo on CPU).
# `motvla fit --config stages/<stage>.yaml --config configs/strategy/ddp.yaml --trainer.devices N`
trainer:
  strategy:
    class_path: lightning.pytorch.strategies.DDPStrategy
    init_args:
      # the buffers (RoPE tables, the state token's scaling) are the same on every process by construction
      broadcast_buffers: false
