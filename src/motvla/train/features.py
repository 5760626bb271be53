"""``motvla data cache-features``: h^DE of every frame of an episode shard set, written once.

Stage 2 at scale never loads the (14B) reasoning backbone: the frozen stage-1 model reasons once over
every frame with the episode's canonical task prompt, and the episodes are rewritten with ``hde``
(float16) and ``hde_mask`` members. The manifest keeps the source's normalisation statistics and
records the backbone (checkpoint path + base hash) so that evaluation reasons with the same model.
The output directory is locked for the whole run (invalidation included): a second cache writer into it is
refused. Online h^DE with ``data.prompt_choice: first`` gives the same conditioning (tested).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError, DataError
from motvla.core.files import write_json_atomic
from motvla.data.formats import EPISODE_FORMAT, Episode
from motvla.data.shards import load_manifest, part_lock, write_shards

COPY_KEYS = (
    "env_id",
    "split",
    "seeds",
    "seed_start",
    "requested",
    "eval_seed_start",
    "image_size",
    "control_mode",
    "camera",
    "extra_layout",
    "steps",
    "prompts",
    "targets",
    "scene",
    "stats",
)


PROMPTS = ("first", "all")


def episode_features(
    backbone, ep: Episode, batch_size: int = 64, conditioning: str = "domain_expert", prompts: str = "first"
) -> tuple[np.ndarray, np.ndarray]:
    """(T, Q, D) float16 h^DE (or, ``conditioning="generalist"``, the generalist's hidden states) and (T, Q) mask of
    every frame of ``ep`` with its first task prompt; ``prompts="all"``: (P, T, Q, D) and (P, T, Q), one per task
    prompt paraphrase, so that stage 2 varies the wording as stage 1 does."""
    from motvla.inference.frames import conditioning_features

    out_h, out_m = [], []
    for prompt in ep.task_prompts if prompts == "all" else ep.task_prompts[:1]:
        hs, ms = [], []
        for i in range(0, len(ep.rgb), batch_size):
            frames = ep.rgb[i : i + batch_size]
            h, m = conditioning_features(
                backbone, frames, [prompt] * len(frames), ep.state[i : i + batch_size], conditioning
            )
            hs.append(h.float().cpu().numpy().astype(np.float16))
            ms.append(m.cpu().numpy())
        out_h.append(np.concatenate(hs))
        out_m.append(np.concatenate(ms))
    if prompts == "all":
        return np.stack(out_h), np.stack(out_m)
    return out_h[0], out_m[0]


class _WithFeatures:
    """``make(i)``: episode i of the source set (read in order) with its h^DE added."""

    def __init__(
        self,
        backbone,
        src: Path,
        batch_size: int,
        conditioning: str = "domain_expert",
        prompts: str = "first",
    ) -> None:
        from motvla.data.shards import IndexedStream, read_episodes

        self.prompts = prompts
        self.backbone = backbone
        self.batch_size = batch_size
        self.conditioning = conditioning
        self.stream = IndexedStream(lambda: read_episodes(src))

    def __call__(self, i: int) -> Episode:
        ep = self.stream(i)
        ep.hde, ep.hde_mask = episode_features(
            self.backbone, ep, self.batch_size, self.conditioning, self.prompts
        )
        ep.validate()
        return ep


def cache_features(
    backbone_ckpt: str | os.PathLike,
    episodes: str | os.PathLike,
    out: str | os.PathLike,
    *,
    batch_size: int = 64,
    progress: bool = True,
    part: tuple[int, int] | None = None,
    device: str = "auto",
    dtype: str = "float32",
    conditioning: str = "domain_expert",
    prompts: str = "first",
) -> dict[str, Any] | None:
    """Writes ``out``: the episodes of ``episodes`` with per-frame h^DE from the stage-1 checkpoint. Resumable.

    ``part = (rank, world)`` (default: from torchrun's ``RANK`` / ``WORLD_SIZE`` or SLURM's ``SLURM_PROCID`` /
    ``SLURM_NTASKS``): this process computes every ``world``-th shard, the same bytes one process writes for it;
    rank 0 writes the manifest once all are there and returns it (the others return None). ``device``: ``auto``
    is this process's GPU (``LOCAL_RANK``) when there is one, else the CPU. ``dtype``: what the backbone reasons
    in, ``float32`` or ``bfloat16`` (half the memory: a 14B backbone in 29 GB instead of 58; h^DE differs by
    bf16 rounding, about 1% of its range, and is stored as float16 either way). ``conditioning``: ``domain_expert``
    (h^DE of a stage-1 checkpoint) or ``generalist`` (the generalist-only baseline: the hidden states of a stage-0
    checkpoint's generalist, :func:`motvla.inference.frames.generalist_features`). ``prompts``: ``first`` (h^DE
    with each episode's canonical prompt) or ``all`` (one h^DE per task prompt paraphrase, P times the work and the
    space; stage 2 with ``data.prompt_choice: random`` then trains on every wording)."""
    from motvla.inference.frames import CONDITIONINGS

    if prompts not in PROMPTS:
        raise ConfigError(f"prompts must be one of {list(PROMPTS)}, got {prompts!r}")
    if conditioning not in CONDITIONINGS:
        raise ConfigError(f"conditioning must be one of {list(CONDITIONINGS)}, got {conditioning!r}")
    place, dtype = _cache_placement(device, dtype)
    src = Path(episodes)
    manifest = load_manifest(src)
    if manifest.get("format") != EPISODE_FORMAT:
        raise DataError(f"{src} holds {manifest.get('format')!r} shards, not episodes")
    if Path(out).resolve() == src.resolve():
        raise ConfigError("--out must differ from --episodes (the source shards are read while writing)")
    rank, world = part or launch_part()
    # Locked before the (slow) backbone load, so a second writer is refused at once; write_shards' own lock
    # on the same directory (or this part's) nests inside this one.
    with part_lock(out, (rank, world), "motvla data cache-features"):
        return _cache(
            backbone_ckpt,
            src,
            Path(out),
            manifest,
            batch_size,
            progress,
            (rank, world),
            place,
            dtype,
            conditioning,
            prompts,
        )


_DTYPES = ("float32", "bfloat16", "float16")


def _cache_placement(device: str, dtype: str):
    """Where the backbone reasons (:func:`motvla.inference.placement.placement` of ``--device`` / ``--dtype``, as
    every inference command spells them) and the dtype the cache records for it (torch's name: ``float32``,
    ``bfloat16``, ``float16``)."""
    from motvla.inference.placement import placement

    place = placement(device, dtype)
    name = str(place.dtype).removeprefix("torch.")
    if name not in _DTYPES:
        raise ConfigError(
            f"dtype must be one of auto, fp32, bf16, fp16 (or {', '.join(_DTYPES)}), got {dtype!r}"
        )
    return place, name


def launch_part() -> tuple[int, int]:
    """(rank, world size) of this process in a launch: torchrun's ``RANK`` / ``WORLD_SIZE``, SLURM's
    ``SLURM_PROCID`` / ``SLURM_NTASKS``, else (0, 1)."""
    for r, w in (("RANK", "WORLD_SIZE"), ("SLURM_PROCID", "SLURM_NTASKS")):
        if r in os.environ and w in os.environ:
            return int(os.environ[r]), int(os.environ[w])
    return 0, 1


def _cache(
    backbone_ckpt: str | os.PathLike,
    src: Path,
    out: Path,
    manifest: dict[str, Any],
    batch_size: int,
    progress: bool,
    part: tuple[int, int],
    place,
    dtype: str,
    conditioning: str,
    prompts: str = "first",
) -> dict[str, Any] | None:
    from motvla.inference.checkpoints import backbone_ref, load_stage1

    stage = "generalist_pretrain" if conditioning == "generalist" else "de_sft"
    backbone, meta = load_stage1(backbone_ckpt, stage=stage, place=place)
    features = {
        "dtype": dtype,
        "hde_dim": backbone.config.hidden_size,
        "num_queries": backbone.config.num_queries,
        "prompt": prompts,
        "conditioning": conditioning,
        "image_size": backbone.config.vision.image_size,
        "backbone": backbone_ref(meta),
    }
    stamp = {**features["backbone"], "dtype": dtype, "conditioning": conditioning, "prompt": prompts}
    if part[0] == 0:
        _invalidate_stale(out, stamp)
    else:  # rank 0 removes another backbone's (or precision's) shards first
        _wait_for_stamp(out, stamp)
    per_shard = max(s["count"] for s in manifest["shards"])
    return write_shards(
        out,
        _WithFeatures(backbone, src, batch_size, conditioning, prompts),
        manifest["num_samples"],
        fmt=EPISODE_FORMAT,
        prefix="features",
        samples_per_shard=per_shard,
        extra={
            **{k: manifest[k] for k in COPY_KEYS if k in manifest},
            "source": str(src),
            "features": features,
        },
        desc=f"{'h^DE' if conditioning == 'domain_expert' else 'generalist'} cache {src.parent.name}/{src.name}",
        progress=progress,
        part=part,
    )


def _wait_for_stamp(out: Path, ref: dict[str, Any], timeout: float = 3600.0) -> None:
    import json
    import time

    stamp = out / ".features-backbone.json"
    deadline = time.monotonic() + timeout
    while not (stamp.is_file() and _same_cache(json.loads(stamp.read_text()), ref)):
        if time.monotonic() > deadline:
            raise TimeoutError(
                f"{out}: rank 0 of this cache-features launch did not start within {timeout:.0f} s"
            )
        time.sleep(0.5)


def _same_cache(stamp: dict[str, Any], ref: dict[str, Any]) -> bool:
    """Whether shards stamped ``stamp`` were cached as ``ref`` asks: the same stage-1 weights, the same dtype (a
    stamp from before the dtype option was float32), conditioning and prompts (before that option: the first)."""
    return (
        stamp.get("trained_hash") == ref["trained_hash"]
        and stamp.get("dtype", "float32") == ref["dtype"]
        and stamp.get("conditioning", "domain_expert") == ref["conditioning"]
        and stamp.get("prompt", "first") == ref.get("prompt", "first")
    )


def _invalidate_stale(out: Path, ref: dict[str, Any]) -> None:
    """A rerun resumes complete shards, but only those written with the same backbone in the same dtype: shards
    cached from another stage-1 checkpoint or precision are removed first (they are derived data)."""
    import json

    stamp = out / ".features-backbone.json"
    if stamp.is_file() and not _same_cache(json.loads(stamp.read_text()), ref):
        stale = [*out.glob("*.tar"), *out.glob(".*.info.json"), out / "manifest.json"]
        print(
            f"[motvla data cache-features] {out} was cached from another stage-1 checkpoint, in another dtype or "
            "with other prompts; rewriting it"
        )
        for f in stale:
            f.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(stamp, ref)


def feature_cache(dm, backbone_ckpt: str | None) -> dict:
    """The ``features`` entry of the feature cache stage 2's episodes are (``hde: cache``): every task's episodes must
    be one (the data module checks that they agree), else a :class:`~motvla.core.errors.DataError` gives the
    `motvla data cache-features` command that writes it."""
    from motvla.core.errors import DataError
    from motvla.data.making import STAGE1_CKPT, cache_features_command

    for task in dm.tasks:
        if task.manifest.get("features") is None:
            env, split = task.manifest.get("env_id", "ENV"), task.manifest.get("split", "train")
            command = cache_features_command(
                f"runs/features/{env}/{split}", task.shards, backbone_ckpt or STAGE1_CKPT
            )
            raise DataError(
                f"{task.shards} holds no feature cache (its manifest has no 'features' entry); write one with "
                f"`{command}` (and the same for the val episodes), then point data.train / data.val at them."
            )
    return dm.manifest["features"]
