"""Inference without Lightning: the trained policy (:mod:`motvla.inference.policy`), its export directory, reading
stage checkpoints of every layout (file, DeepSpeed, DCP) safely, rebuilding a stage-1 backbone from its recorded
base, fast reasoning on camera frames, and the latency bench.

May import: core, model, data (formats and statistics, never a DataModule). Must never import: Lightning, train,
sim, serving, experiments, cli."""
