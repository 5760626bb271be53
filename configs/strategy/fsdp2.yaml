# FSDP2 (torch's fully_shard) over all processes of all nodes: motvla.train.strategies.FSDP2Strategy (Lightning's
# ModelParallelStrategy, data parallel only). Each MoT layer (generalist + expert) is one sharding unit
# (motvla.train.strategies.shard_mot, applied by the stage in configure_model).
# `motvla fit --config stages/de_sft.yaml --config configs/strategy/fsdp2.yaml --trainer.devices N`
trainer:
  strategy:
    class_path: motvla.train.strategies.FSDP2Strategy
