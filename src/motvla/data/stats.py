"""Normalisation statistics of episode shards, and the normaliser that uses them.

``motvla data stats DIR`` computes per-dimension min / max / mean / std of the robot state, the
privileged simulator state (when the episodes carry it) and the actions over every frame of an
episode shard set and stores them in its manifest (holding the directory's lock, so not while a writer
is still writing it). The same numbers
travel inside stage-2 checkpoints, and the policy refuses observations whose dimensions differ.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from motvla.core.errors import DataError
from motvla.core.files import OutputLock
from motvla.data.formats import EPISODE_FORMAT, BadSample, Episode
from motvla.data.shards import load_manifest, shard_urls, update_manifest
from motvla.model.state import check_finite_stats, minmax_scaling


class RunningStats:
    """Per-dimension min, max, mean and std over rows of (N, D) arrays, in float64."""

    def __init__(self) -> None:
        self.n = 0
        self.sum: np.ndarray | None = None
        self.sq: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        if not np.isfinite(x).all():  # one NaN would make every statistic of its dimension NaN
            raise DataError(f"RunningStats.update got {int((~np.isfinite(x)).sum())} non-finite value(s)")
        if self.sum is None:
            self.sum = x.sum(0)
            self.sq = (x**2).sum(0)
            self.min = x.min(0)
            self.max = x.max(0)
        else:
            if x.shape[1] != self.sum.shape[0]:
                raise DataError(
                    f"dimension changed from {self.sum.shape[0]} to {x.shape[1]} between episodes"
                )
            self.sum += x.sum(0)
            self.sq += (x**2).sum(0)
            self.min = np.minimum(self.min, x.min(0))
            self.max = np.maximum(self.max, x.max(0))
        self.n += len(x)

    def to_dict(self) -> dict[str, list[float]]:
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sq / self.n - mean**2, 0.0))
        return {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": mean.tolist(),
            "std": std.tolist(),
        }


def compute_episode_stats(shard_dir: str | os.PathLike, progress: bool = True) -> dict[str, Any]:
    """Reads every episode of a shard set (images skipped) and stores the statistics in its manifest.

    The directory is locked from the first read to the manifest update: statistics of a set that another
    process is still writing (or rewriting) would describe neither the old nor the new set.
    """
    load_manifest(shard_dir)  # not a shard set: that error, before the directory is locked
    with OutputLock(shard_dir, what="motvla data stats", create=False):
        return _episode_stats(shard_dir, progress)


def _episode_stats(shard_dir: str | os.PathLike, progress: bool) -> dict[str, Any]:
    import webdataset as wds
    from tqdm.auto import tqdm

    manifest = load_manifest(shard_dir)
    urls = shard_urls(shard_dir, EPISODE_FORMAT)
    state, actions, priv, extra = RunningStats(), RunningStats(), RunningStats(), RunningStats()
    n_eps = 0
    bar = tqdm(total=manifest.get("num_samples"), desc="episode stats", unit="episode", disable=not progress)
    for url in urls:
        for raw in wds.DataPipeline(wds.SimpleShardList([url]), wds.tarfile_to_samples()):
            try:
                ep = Episode.from_wds(raw, load_rgb=False)  # refuses NaN / inf in state, actions, privileged
            except BadSample as e:
                raise DataError(
                    f"{url}: sample {raw.get('__key__', '?')!r} cannot go into the statistics: {e} No statistics "
                    "were written; regenerate the shard set without that episode, then rerun `motvla data stats`."
                ) from e
            state.update(ep.state)
            actions.update(ep.actions)
            if ep.privileged is not None:
                priv.update(ep.privileged)
            if ep.extra is not None:
                extra.update(ep.extra)
            n_eps += 1
            bar.update(1)
    bar.close()
    if n_eps == 0:
        raise DataError(f"{shard_dir} holds no episodes.")
    stats = {
        "state": state.to_dict(),
        "actions": actions.to_dict(),
        "num_frames": state.n,
        **({"privileged": priv.to_dict()} if priv.n == state.n else {}),
        **({"extra": extra.to_dict()} if extra.n == state.n else {}),
        "num_episodes": n_eps,
    }
    for k in (
        "state",
        "actions",
        "privileged",
        "extra",
    ):  # finite inputs can still overflow float64's squares
        if k in stats:
            check_finite_stats(
                stats[k], f"the statistics of {shard_dir} ({k})", ("min", "max", "mean", "std")
            )
    update_manifest(shard_dir, stats=stats)
    return stats


class Normalizer:
    """Per-dimension min-max scaling to [-1, 1] with a floor on the range (near-constant dims stay finite).

    Statistics holding NaN or inf are refused; ``where`` names them in the error (e.g. ``DIR/manifest.json
    stats.state``)."""

    def __init__(
        self,
        stats: dict[str, list[float]],
        min_range: float = 1e-2,
        where: str = "the normalisation statistics",
    ) -> None:
        check_finite_stats(stats, where)
        self.lo, self.scale = minmax_scaling(
            np.asarray(stats["min"], np.float32), np.asarray(stats["max"], np.float32), min_range
        )
        self.stats = stats

    @property
    def dim(self) -> int:
        return len(self.lo)

    def _check(self, x: np.ndarray, what: str) -> None:
        if x.shape[-1] != self.dim:
            raise DataError(
                f"{what} has {x.shape[-1]} dimensions but the normalisation statistics have {self.dim}; the data "
                "(or the policy's observations) come from a different robot, control mode or state layout."
            )

    def normalize(self, x: np.ndarray, what: str = "array") -> np.ndarray:
        self._check(x, what)
        return ((x - self.lo) / self.scale * 2 - 1).astype(np.float32)

    def unnormalize(self, y: np.ndarray, what: str = "array") -> np.ndarray:
        self._check(y, what)
        return ((y + 1) / 2 * self.scale + self.lo).astype(np.float32)


def manifest_dirs(spec: str) -> list[str]:
    """The shard-set directories of a source (a directory, or the directories of its shards' paths)."""
    if os.path.isdir(spec):
        return [spec]
    dirs = sorted({os.path.dirname(u) for u in shard_urls(spec)})
    return [d for d in dirs if os.path.isfile(os.path.join(d, "manifest.json"))]


def merged_state_stats(dirs: list[str]) -> dict[str, list[float]] | None:
    """Per-dimension min / max of the robot state over the shard sets in ``dirs`` whose manifests record them
    (robot VQA manifests carry their episodes' ``state_stats``), merged; None if none does. Non-finite ones are
    refused, naming the manifest; sets of different widths (two robots) too."""
    found = []
    for d in dirs:
        st = load_manifest(d).get("state_stats")
        if st is not None:
            check_finite_stats(st, f"{d}/manifest.json state_stats")
            found.append((d, st))
    if not found:
        return None
    dims = {len(st["min"]) for _, st in found}
    if len(dims) > 1:
        raise DataError(
            "the training sources' robot states have different widths "
            f"{ {d: len(st['min']) for d, st in found} }; stage 1 reads one state layout (one robot)."
        )
    return {
        "min": np.min([st["min"] for _, st in found], 0).tolist(),
        "max": np.max([st["max"] for _, st in found], 0).tolist(),
    }
