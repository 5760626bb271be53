"""Data: shard formats, writers and readers, normalisation statistics, the DataModules, the LeRobot and LLaVA
converters, procedural VQA, and the simulator-free robot VQA written from episodes (motion steps, scene
descriptions). Knows no LightningModule.

May import: core, model, Lightning (the DataModules). Must never import: sim, train, inference, serving, cli.

Names load lazily, so that inference (which needs the formats and the normalisation statistics, never a
DataModule) does not import Lightning."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "EpisodeDataModule": "episodes",
    "window_indices": "episodes",
    "FORMAT_VERSION": "formats",
    "BadSample": "formats",
    "Episode": "formats",
    "VQASample": "formats",
    "BadDataError": "pipeline",
    "BadDataTracker": "pipeline",
    "Mixture": "pipeline",
    "Source": "pipeline",
    "Skip": "shards",
    "load_manifest": "shards",
    "read_episodes": "shards",
    "IndexedStream": "shards",
    "shard_urls": "shards",
    "write_shards": "shards",
    "Normalizer": "stats",
    "compute_episode_stats": "stats",
    "VQADataModule": "vqa",
    "collate_vqa": "vqa",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'motvla.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f"motvla.data.{_WHERE[name]}"), name)


def __dir__() -> list[str]:
    return __all__
