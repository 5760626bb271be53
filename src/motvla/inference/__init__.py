"""Inference without Lightning: reading stage checkpoints, rebuilding a stage-1 backbone from its recorded base,
and fast reasoning on camera frames. The stages, the policy, the feature cache and the CLI call this; it never
imports ``lightning`` or :mod:`motvla.stages`."""
