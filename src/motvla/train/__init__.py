"""Training: the stages (LightningModules of stage 0, 1 and 2 joining the model and the data), their callbacks,
the strategies (DDP, DeepSpeed ZeRO, FSDP2), optimisation, resume, atomic checkpoint IO, collectives with
deadlines, the memory planner and the stage-2 feature cache.

May import: core, model, data, sim (the rollout callback), inference (checkpoint reading, the policy of the
rollout callback), Lightning. Must never be imported by: model, data, sim, inference, serving."""
