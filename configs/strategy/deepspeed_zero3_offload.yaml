# DeepSpeed zero3 with CPU offload: `motvla fit --config stages/<stage>.yaml --config configs/strategy/deepspeed_zero3_offload.yaml`.
# GPUs (NCCL) or CPU processes (gloo) alike: motvla.train.strategies.DeepSpeedStrategy. The ZeRO settings are in
# configs/deepspeed/zero3_offload.json (a path relative to the working directory or to the repository).
trainer:
  strategy:
    class_path: motvla.train.strategies.DeepSpeedStrategy
    init_args:
      config: configs/deepspeed/zero3_offload.json
      # the frozen generalist is rebuilt from its recorded source: saving it in every checkpoint would add ~28 GB at 14B
      exclude_frozen_parameters: true
