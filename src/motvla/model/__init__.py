"""MoTVLA model code, plain ``torch.nn``: the Mixture-of-Transformers backbone, the action expert, configs,
prompting, weights and their loading.

May import: :mod:`motvla.core` and no other motvla package. Everything else may import it."""

from motvla.model.backbone import FastOutput, KVCache, MoTBackbone
from motvla.model.config import PRESETS, MoTVLAConfig, VisionConfig, preset
from motvla.model.masks import TokenLayout, dense_mask, segment_mask_mod
from motvla.model.motvla import FastReasoning, MoTVLA, SlowReasoning
from motvla.model.weights import CheckpointError

__all__ = [
    "PRESETS",
    "CheckpointError",
    "FastOutput",
    "FastReasoning",
    "KVCache",
    "MoTBackbone",
    "MoTVLA",
    "MoTVLAConfig",
    "SlowReasoning",
    "TokenLayout",
    "VisionConfig",
    "dense_mask",
    "preset",
    "segment_mask_mod",
]
