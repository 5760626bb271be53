"""The tasks of a stage-2 mixture (one action expert over several tasks' episodes, the paper's multitask policy):
each task's shard set, manifest and statistics (:class:`Task`), the sources a data module is given, one set of
statistics over every task (``normalization: joint``), and the zero padding that brings a narrower task to the
widest one's width."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError, DataError
from motvla.data.formats import EPISODE_FORMAT
from motvla.data.pipeline import Source
from motvla.data.shards import load_manifest
from motvla.data.stats import Normalizer

SHARED_BY_TASKS = ("image_size", "camera")
"""What every task of a mixture must share: one expert sees them all."""


@dataclass
class Task:
    """One task of the stage-2 mixture: its shard set, manifest and the statistics its windows are scaled by."""

    name: str
    shards: str
    manifest: dict[str, Any]
    stats: dict[str, Any] | None
    state_norm: dict[str, Normalizer] | None = None
    action_norm: Normalizer | None = None

    @property
    def action_dim(self) -> int:
        return len(self.manifest["stats"]["actions"]["min"])

    def state_width(self, keys: tuple[str, ...]) -> int:
        return sum(len(self.manifest["stats"][k]["min"]) for k in keys)


def sources_of(spec: str | list[Any], option: str) -> list[Source]:
    if isinstance(spec, str | os.PathLike):
        return [Source(str(spec))]
    out = [
        s if isinstance(s, Source) else Source(**s) if isinstance(s, dict) else Source(str(s)) for s in spec
    ]
    if not out:
        raise ConfigError(f"{option} is an empty list: give at least one episode shard set")
    return out


def read_task(src: Source, keys: tuple[str, ...], normalize: bool) -> Task:
    """A shard set's manifest, checked: episodes, and (with ``normalize``) statistics for ``keys`` and the actions."""
    manifest = load_manifest(src.shards)
    if manifest.get("format") != EPISODE_FORMAT:
        raise DataError(f"{src.shards} holds {manifest.get('format')!r} shards, not episodes.")
    stats = manifest.get("stats")
    if normalize:
        if stats is None:
            raise DataError(
                f"{src.shards}/manifest.json has no normalisation statistics; run "
                f"`motvla data stats {src.shards}` first (or set normalize: false)."
            )
        missing = [k for k in (*keys, "actions") if k not in stats]
        if missing:
            raise DataError(
                f"{src.shards}/manifest.json has no statistics for {missing}; the episodes were "
                f"written without them or before they were computed: run `motvla data stats {src.shards}`."
            )
    name = src.name or manifest.get("env_id") or os.path.basename(os.path.normpath(src.shards))
    return Task(str(name), src.shards, manifest, stats)


def joint_stats(per_task: list[dict[str, Any]], keys: tuple[str, ...], names: list[str]) -> dict[str, Any]:
    """One set of statistics over every task (``normalization: joint``): per dimension the smallest minimum and the
    largest maximum (what the scaling reads, exact); mean and std the tasks' equal-weight mixture (informative)."""
    out: dict[str, Any] = {}
    for k in keys:
        widths = {len(s[k]["min"]) for s in per_task}
        if len(widths) > 1:
            raise ConfigError(
                f"normalization: joint scales every task by one set of statistics, but the tasks {names} have "
                f"{k} of widths {[len(s[k]['min']) for s in per_task]}; use normalization: per_task."
            )
        lo = np.min([s[k]["min"] for s in per_task], axis=0)
        hi = np.max([s[k]["max"] for s in per_task], axis=0)
        entry = {"min": lo.tolist(), "max": hi.tolist()}
        if all("mean" in s[k] and "std" in s[k] for s in per_task):
            mean = np.mean([s[k]["mean"] for s in per_task], axis=0)
            second = np.mean([np.square(s[k]["std"]) + np.square(s[k]["mean"]) for s in per_task], axis=0)
            entry.update(mean=mean.tolist(), std=np.sqrt(np.maximum(second - mean**2, 0)).tolist())
        out[k] = entry
    return out


def pad_last(x: np.ndarray, width: int | None) -> np.ndarray:
    """``x`` (T, d) with zeros appended to ``width`` columns (a task narrower than the widest of a mixture)."""
    if width is None or x.shape[1] == width:
        return x
    return np.concatenate([x, np.zeros((x.shape[0], width - x.shape[1]), x.dtype)], axis=1)


def check_tasks_agree(tasks: list[Task], use_rgb: bool, use_hde: bool) -> None:
    """Raises unless every task of a mixture was recorded alike where one expert must see them alike (frame size,
    camera) and, with cached h^DE, cached by the same stage-1 backbone."""
    first = tasks[0]
    for t in tasks[1:]:
        for k in SHARED_BY_TASKS:
            if k == "image_size" and not use_rgb:
                continue
            a, b = first.manifest.get(k), t.manifest.get(k)
            if a is not None and b is not None and a != b:
                raise DataError(
                    f"the tasks of data.train differ in {k}: {first.name} ({first.shards}) has {a!r}, {t.name} "
                    f"({t.shards}) {b!r}; one action expert sees every task alike (record them alike)."
                )
        if use_hde:
            fa, fb = first.manifest.get("features") or {}, t.manifest.get("features") or {}
            for k in ("hde_dim", "num_queries", "backbone"):
                if fa.get(k) != fb.get(k):
                    raise DataError(
                        f"the feature caches of the tasks {first.name} and {t.name} differ in {k} "
                        f"({fa.get(k)!r} vs {fb.get(k)!r}): cache every task with the same stage-1 checkpoint."
                    )
