"""Shard formats, writers and DataModules. Knows no LightningModule."""

from motvla.data.episodes import EpisodeDataModule, window_indices
from motvla.data.formats import FORMAT_VERSION, BadSample, Episode, VQASample
from motvla.data.pipeline import BadDataError, BadDataTracker, Mixture, Source
from motvla.data.shards import Skip, load_manifest, shard_urls, write_shards
from motvla.data.stats import Normalizer, compute_episode_stats
from motvla.data.vqa import VQADataModule, collate_vqa

__all__ = [
    "FORMAT_VERSION",
    "BadDataError",
    "BadDataTracker",
    "BadSample",
    "Episode",
    "EpisodeDataModule",
    "Mixture",
    "Normalizer",
    "Skip",
    "Source",
    "VQADataModule",
    "VQASample",
    "collate_vqa",
    "compute_episode_stats",
    "load_manifest",
    "shard_urls",
    "window_indices",
    "write_shards",
]
