"""Writing and finding shard sets: deterministic, resumable, with a manifest.

A shard set is a directory ``<dir>/`` holding ``<prefix>-000000.tar, ...`` and ``manifest.json``
(format, version, counts per source and mode, what was filtered and why, normalisation statistics for
episodes). Sample ``i`` is made by ``make(i)`` and lands in shard ``i // samples_per_shard``, so a rerun
writes the same bytes, and an interrupted run resumes at the first shard that is not complete: each
shard is written to a temporary name and renamed when done, with a small ``.info.json`` beside it.

One writer at a time: :func:`write_shards` and :func:`update_manifest` hold an
:class:`~motvla.core.files.OutputLock` on the directory (a second writer is refused, naming the first), and the
temporary files of a killed run are removed when the next one starts.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from motvla.core.errors import ConfigError, DataError, MissingPathError
from motvla.core.files import OutputLock, temp_path, write_json_atomic
from motvla.data.formats import EPISODE_FORMAT, FORMAT_VERSION, VQA_FORMAT, Episode, VQASample

MANIFEST = "manifest.json"


@dataclass
class Skip:
    """``make(i)`` returns this for an input it filters out; ``reason`` is counted in the manifest."""

    reason: str


def write_shards(
    out_dir: str | os.PathLike,
    make: Callable[[int], Any],
    num_samples: int,
    *,
    fmt: str,
    prefix: str = "shard",
    samples_per_shard: int = 256,
    extra: dict[str, Any] | None = None,
    desc: str = "writing shards",
    progress: bool = True,
    workers: int = 1,
    pool: Any = None,
    part: tuple[int, int] = (0, 1),
    record: dict[str, Any] | None = None,
) -> dict[str, Any] | None:
    """Writes samples ``make(0) .. make(num_samples - 1)`` (VQASample / Episode / Skip) into shards.

    ``part = (rank, world)``: this process writes the shards ``s`` with ``s % world == rank`` of the same set
    (several processes or nodes sharing the work, e.g. one per GPU); the shards are the ones one process writes,
    byte for byte. Rank 0 then waits for the others' shards (:data:`PART_TIMEOUT` seconds) and writes the
    manifest, which it returns; the other ranks return None.

    With ``workers > 1``, samples are made in that many spawned processes (``make`` must be picklable,
    e.g. a ``functools.partial`` of a module-level function) and written in index order, so the output
    is the same as with one worker. ``pool`` (a ``multiprocessing`` pool from :func:`worker_pool`) is
    used instead of starting one, so several shard sets share the workers' start-up (and their cached
    simulators). Returns the manifest (also written to ``out_dir/manifest.json``).

    ``extra`` is recorded in the manifest and is also each shard's settings: a shard written with other settings is
    rewritten. ``record`` is written to the manifest only (e.g. how many samples were attempted, which grows when a
    set is extended: the shards already written stay valid).

    ``out_dir`` is locked while it is written: a second writer (another process, or another thread) raises
    :class:`~motvla.core.files.OutputLockedError` naming this one, instead of replacing its shards.
    """
    if samples_per_shard < 1:
        raise ConfigError(f"samples_per_shard must be >= 1, got {samples_per_shard}")
    rank, world = part
    if not 0 <= rank < world:
        raise ConfigError(f"part (rank, world) must have 0 <= rank < world, got {part}")
    args = (
        make,
        num_samples,
        fmt,
        prefix,
        samples_per_shard,
        extra,
        desc,
        progress,
        workers,
        pool,
        part,
        record,
    )
    with part_lock(out_dir, part, f"write_shards ({desc})"):
        return _write_shards(Path(out_dir), *args)


def part_lock(out_dir: str | os.PathLike, part: tuple[int, int], what: str) -> OutputLock:
    """The lock of one writer of ``out_dir``: the directory itself for a single writer; with several
    (``part = (rank, world)``), one lock per part, so that two launches into the same directory collide on their
    ranks. A part leaves killed writers' temporary files alone: another host's live writer has a pid this host
    does not know."""
    rank, world = part
    if world == 1:
        return OutputLock(out_dir, what=what)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    return OutputLock(
        Path(out_dir) / f".part-{rank}-of-{world}", what=f"{what} part {rank}/{world}", clean=False
    )


# How long rank 0 of a shared write waits for the other parts' shards (seconds); MOTVLA_PART_TIMEOUT overrides
PART_TIMEOUT = 6 * 3600


def _write_shards(
    out: Path,
    make: Callable[[int], Any],
    num_samples: int,
    fmt: str,
    prefix: str,
    samples_per_shard: int,
    extra: dict[str, Any] | None,
    desc: str,
    progress: bool,
    workers: int,
    pool: Any,
    part: tuple[int, int],
    record: dict[str, Any] | None,
) -> dict[str, Any] | None:
    from tqdm.auto import tqdm

    n_shards = max(1, -(-num_samples // samples_per_shard))
    infos = []
    rank, world = part
    mine = [s for s in range(n_shards) if s % world == rank]
    total = sum(min(num_samples, (s + 1) * samples_per_shard) - s * samples_per_shard for s in mine)
    bar = tqdm(total=total, desc=desc if world == 1 else f"{desc} [part {rank}/{world}]", unit="sample",
               disable=not progress)  # fmt: skip
    own = pool is None and workers > 1
    if own:
        pool = worker_pool(workers)
    try:
        _write_all(out, make, num_samples, mine, prefix, samples_per_shard, infos, bar, pool, extra)
    finally:
        if own:
            pool.terminate()
    bar.close()
    if world > 1:
        if rank != 0:
            return None
        infos = _wait_for_parts(out, num_samples, n_shards, prefix, samples_per_shard, extra, world, progress)
    manifest = {
        "format": fmt,
        "version": FORMAT_VERSION,
        "num_samples": sum(i["count"] for i in infos),
        "num_shards": len(infos),
        "shards": [{"name": i["name"], "count": i["count"]} for i in infos],
        "sources": dict(sum((Counter(i["sources"]) for i in infos), Counter())),
        "modes": dict(sum((Counter(i["modes"]) for i in infos), Counter())),
        "filtered": dict(sum((Counter(i["filtered"]) for i in infos), Counter())),
        **(extra or {}),
        **(record or {}),
    }
    _atomic_json(out / MANIFEST, manifest)
    return manifest


def worker_pool(workers: int):
    """A process pool for :func:`write_shards`; spawn, not fork: simulators and renderers do not survive a
    fork of an initialised parent."""
    import multiprocessing as mp

    return mp.get_context("spawn").Pool(workers)


def _done(out: Path, name: str, lo: int, hi: int, settings: Any) -> dict[str, Any] | None:
    """The info of shard ``name`` when it is complete for samples [lo, hi) written with ``settings``, else None."""
    info_path = out / f".{name}.info.json"
    if (out / name).is_file() and info_path.is_file():
        info = json.loads(info_path.read_text())
        if info.get("range") == [lo, hi] and info.get("settings") == settings:
            return info
    return None


def _wait_for_parts(out, num_samples, n_shards, prefix, samples_per_shard, extra, world, progress) -> list:
    """Rank 0 of a shared write: every shard's info once the other parts have written theirs (polled)."""
    import time

    from tqdm.auto import tqdm

    settings = json.loads(json.dumps(extra or {}))
    deadline = time.monotonic() + float(os.environ.get("MOTVLA_PART_TIMEOUT", PART_TIMEOUT))
    infos: dict[int, dict[str, Any]] = {}
    bar = tqdm(
        total=n_shards, desc=f"waiting for the {world - 1} other part(s)", unit="shard", disable=not progress
    )
    while True:
        for s in range(n_shards):
            if s not in infos:
                lo, hi = s * samples_per_shard, min(num_samples, (s + 1) * samples_per_shard)
                info = _done(out, f"{prefix}-{s:06d}.tar", lo, hi, settings)
                if info is not None:
                    infos[s] = info
                    bar.update(1)
        if len(infos) == n_shards:
            bar.close()
            return [infos[s] for s in range(n_shards)]
        if time.monotonic() > deadline:
            missing = [s for s in range(n_shards) if s not in infos]
            raise TimeoutError(
                f"{out}: the shards {missing[:8]} of the other parts (written by ranks "
                f"{sorted({s % world for s in missing})}) did not appear within the part timeout; rerun those "
                "ranks (complete shards are kept) or raise MOTVLA_PART_TIMEOUT."
            )
        time.sleep(1.0)


def _write_all(out, make, num_samples, shards, prefix, samples_per_shard, infos, bar, pool, extra) -> None:
    import webdataset as wds

    # A shard is reused only if it was written with the same settings (``extra``, e.g. the camera):
    # resuming after a settings change rewrites it instead of mixing old and new samples.
    settings = json.loads(json.dumps(extra or {}))

    for s in shards:
        name = f"{prefix}-{s:06d}.tar"
        info_path = out / f".{name}.info.json"
        lo, hi = s * samples_per_shard, min(num_samples, (s + 1) * samples_per_shard)
        info = _done(out, name, lo, hi, settings)
        if info is not None:
            infos.append(info)
            bar.update(hi - lo)
            continue
        sources: Counter = Counter()
        modes: Counter = Counter()
        filtered: Counter = Counter()
        count = 0
        tmp = temp_path(out / name)
        # A fixed integer mtime: the shard bytes are a function of the samples alone (reproducible sets),
        # and no PAX header per member (a float mtime needs one, which doubles the header parsing on read).
        samples = pool.imap(make, range(lo, hi)) if pool is not None else map(make, range(lo, hi))
        try:
            with wds.TarWriter(str(tmp), mtime=0) as w:
                for sample in samples:
                    bar.update(1)
                    if isinstance(sample, Skip):
                        filtered[sample.reason] += 1
                        continue
                    w.write(sample.to_wds())
                    count += 1
                    sources[getattr(sample, "source", None) or getattr(sample, "env_id", "?")] += 1
                    if hasattr(sample, "mode"):
                        modes[sample.mode] += 1
        except BaseException:
            # A failed shard leaves no file behind (a killed run's is removed by the next run).
            tmp.unlink(missing_ok=True)
            raise
        info = {
            "name": name,
            "range": [lo, hi],
            "settings": settings,
            "count": count,
            "sources": dict(sources),
            "modes": dict(modes),
            "filtered": dict(filtered),
        }
        os.replace(tmp, out / name)
        _atomic_json(info_path, info)
        infos.append(info)


def _atomic_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj, indent=2)


def load_manifest(shard_dir: str | os.PathLike) -> dict[str, Any]:
    path = Path(shard_dir) / MANIFEST
    if not path.is_file():
        from motvla.data.making import how_to_make

        raise MissingPathError(
            f"{path} not found: {shard_dir} is not a motvla shard set; {how_to_make(shard_dir)}."
        )
    m = json.loads(path.read_text())
    if m.get("version") != FORMAT_VERSION:
        raise DataError(f"{path} has format version {m.get('version')}; this motvla reads {FORMAT_VERSION}.")
    return m


def update_manifest(shard_dir: str | os.PathLike, **fields: Any) -> dict[str, Any]:
    """Sets ``fields`` in a shard set's manifest (under the directory's lock: not while a writer runs)."""
    load_manifest(shard_dir)  # a directory that is not a shard set is an error before it is locked
    with OutputLock(shard_dir, what="update_manifest", create=False):
        m = load_manifest(shard_dir)
        m.update(fields)
        _atomic_json(Path(shard_dir) / MANIFEST, m)
    return m


def shard_counts(spec: str | os.PathLike | list[str]) -> dict[str, int]:
    """Sample count of every shard of the shard-set directories in ``spec`` (others are unknown)."""
    if isinstance(spec, list | tuple):
        out: dict[str, int] = {}
        for s in spec:
            out.update(shard_counts(s))
        return out
    spec = str(spec)
    if not os.path.isdir(spec):
        return {}
    return {os.path.join(spec, s["name"]): s["count"] for s in load_manifest(spec)["shards"]}


def shard_urls(spec: str | os.PathLike | list[str], fmt: str | None = None) -> list[str]:
    """Shard paths from a shard-set directory (its manifest), a glob, a brace pattern or a list."""
    import glob

    import webdataset as wds

    if isinstance(spec, list | tuple):
        return [u for s in spec for u in shard_urls(s, fmt)]
    spec = str(spec)
    if os.path.isdir(spec):
        m = load_manifest(spec)
        if fmt is not None and m.get("format") != fmt:
            raise DataError(f"{spec} holds {m.get('format')!r} shards, expected {fmt!r}.")
        urls = [os.path.join(spec, s["name"]) for s in m["shards"] if s["count"] > 0]
    elif any(c in spec for c in "*?["):
        urls = sorted(glob.glob(spec))
    elif "://" not in spec and "{" not in spec and not spec.endswith(".tar") and not os.path.exists(spec):
        from motvla.data.making import how_to_make  # a shard-set directory that is not there

        raise MissingPathError(f"{spec} not found: no such shard set; {how_to_make(spec)}.")
    else:
        urls = list(wds.shardlists.expand_urls(spec))
    if not urls:
        raise MissingPathError(f"no shards found for {spec!r}.")
    missing = [u for u in urls if "://" not in u and not os.path.exists(u)]
    if missing:
        raise MissingPathError(f"shards not found: {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    return urls


def read_episodes(ep_dir: str | os.PathLike, load_rgb: bool = True) -> Iterator[Episode]:
    """The episodes of an episode shard set, in shard order (``load_rgb=False`` skips decoding the frames)."""
    import webdataset as wds

    for raw in wds.DataPipeline(
        wds.SimpleShardList(shard_urls(ep_dir, EPISODE_FORMAT)), wds.tarfile_to_samples()
    ):
        yield Episode.from_wds(raw, load_rgb=load_rgb)


def read_vqa(vqa_dir: str | os.PathLike) -> Iterator[VQASample]:
    """The samples of a VQA shard set, in shard order."""
    import webdataset as wds

    for raw in wds.DataPipeline(
        wds.SimpleShardList(shard_urls(vqa_dir, VQA_FORMAT)), wds.tarfile_to_samples()
    ):
        yield VQASample.from_wds(raw)


class IndexedStream:
    """``make(i)`` over a stream of samples produced in index order (restarted if asked to go back)."""

    def __init__(self, factory) -> None:
        self.factory = factory
        self.it = None
        self.pos = 0

    def __call__(self, i: int) -> Any:
        if self.it is None or i < self.pos:
            self.it, self.pos = self.factory(), 0
        while self.pos < i:
            next(self.it)
            self.pos += 1
        self.pos += 1
        return next(self.it)
