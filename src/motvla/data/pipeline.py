"""webdataset pipelines: shard splitting, shuffling, resampling, mixtures, and bad-data accounting.

Splitting across nodes and workers, shuffling and resampling are webdataset's (``split_by_node`` and
``split_by_worker`` passed explicitly). A sample that cannot be used (corrupt tar member, missing key,
undecodable image, over-long prompt, wrong-shaped array) is skipped, counted and logged with its key
and shard; once more than ``max_bad_fraction`` of the samples seen are bad, the run stops with an
error that says so. Nothing is dropped silently.
"""

from __future__ import annotations

import gc
import itertools
import logging
import os
import random
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from motvla.core.errors import ConfigError, MotvlaError
from motvla.data.formats import BadSample

log = logging.getLogger("motvla.data")


class BadDataError(MotvlaError, RuntimeError):
    """Too many bad samples: the data, not the run, needs fixing."""


class BadDataTracker:
    """Counts good and bad samples of one pipeline (per dataloader worker) and enforces a limit."""

    def __init__(self, max_bad_fraction: float = 0.01, min_samples: int = 50, name: str = "data") -> None:
        if not 0 <= max_bad_fraction <= 1:
            raise ConfigError(f"max_bad_fraction must be in [0, 1], got {max_bad_fraction}")
        self.max_bad_fraction = max_bad_fraction
        self.min_samples = min_samples
        self.name = name
        self.good = 0
        self.bad = 0
        self.reasons: Counter = Counter()
        self.examples: list[str] = []

    def ok(self) -> None:
        self.good += 1

    def record(self, key: str, shard: str, reason: str, count: int = 1) -> None:
        self.bad += count
        self.reasons[reason.split(":")[0][:80]] += 1
        msg = f"[{self.name}] skipped bad sample {key!r} in {shard}: {reason}"
        if len(self.examples) < 20:
            self.examples.append(msg)
        if self.bad <= 20 or self.bad % 100 == 0:
            log.warning("%s (%d bad of %d so far)", msg, self.bad, self.good + self.bad)
        self.check()

    def tar_error(self, exn: Exception) -> bool:
        """webdataset handler for tar-level errors (corrupt member, truncated shard): record, continue."""
        shard = next((a for a in reversed(exn.args) if isinstance(a, str) and ".tar" in a), "?")
        self.record("<tar member>", shard, f"{type(exn).__name__}: {exn.args[0] if exn.args else exn}")
        return True

    def check(self, final: bool = False) -> None:
        """Raises once the bad fraction exceeds the limit (after ``min_samples``, or at the end of the stream)."""
        seen = self.good + self.bad
        if (final or seen >= self.min_samples) and self.bad > self.max_bad_fraction * seen:
            raise BadDataError(
                f"[{self.name}] {self.bad} of {seen} samples were bad ({self.bad / seen:.1%} > "
                f"max_bad_fraction={self.max_bad_fraction:.1%}). Reasons: {dict(self.reasons)}. "
                f"First ones: {self.examples[:3]}. Fix or regenerate the shards, or raise max_bad_fraction."
            )

    def summary(self) -> dict[str, Any]:
        return {"good": self.good, "bad": self.bad, "reasons": dict(self.reasons)}


_DECODE_ERRORS = (BadSample, ValueError, KeyError, OSError)


def decode_stage(
    fn: Callable[[dict[str, Any]], Any], tracker: BadDataTracker, chunk: int = 1
) -> Callable[[Iterator[dict]], Iterator[Any]]:
    """A pipeline stage applying ``fn`` to raw samples; ``BadSample`` (or any decode error) is recorded.

    It takes ``chunk`` raw samples at a time, decodes them one after the other, then hands them on in
    order: the same samples and results, and each sample is counted (or recorded as bad, with its key
    and shard) when its turn comes. Reading ``chunk`` samples, then decoding ``chunk``, keeps each
    one's code and data in the CPU caches: 15-25 us a sample less for 32 px VQA scenes at 16-64. Events of
    the stream itself (a corrupt member, a short shard) are then recorded up to ``chunk - 1`` samples
    earlier relative to the decode events around them; the totals are the same.
    """

    def stage(src: Iterator[dict]) -> Iterator[Any]:
        while raws := list(itertools.islice(src, max(chunk, 1))):
            results: list[tuple[bool | None, Any]] = []
            for raw in raws:
                try:
                    results.append((True, fn(raw)))
                except _DECODE_ERRORS as e:
                    results.append((False, e))
                except Exception as e:  # not a decode error: raised when this sample's turn comes
                    results.append((None, e))
                    break
            for raw, (ok, out) in zip(raws, results, strict=False):
                if ok:
                    tracker.ok()
                    yield out
                elif ok is None:
                    raise out
                else:
                    key, url = raw.get("__key__", "?"), raw.get("__url__", "?")
                    tracker.record(key, url, f"{type(out).__name__}: {out}")
        tracker.check(final=True)

    return stage


def read_shards(tracker: BadDataTracker, expected: dict[str, int] | None) -> Callable:
    """Stage: shard urls -> raw samples, shard by shard, checking each shard's sample count.

    Python's tarfile ends a stream quietly at a corrupt header, so a damaged shard would lose its
    remaining samples without a word; comparing with the manifest's count makes that loss a recorded
    bad-data event. So is a shard holding more samples than its manifest counts (a stale manifest).
    """
    import webdataset as wds

    expand = wds.tarfile_to_samples(handler=tracker.tar_error)

    def stage(src: Iterator[dict]) -> Iterator[dict]:
        for shard in src:
            n = 0
            for sample in expand(iter([shard])):
                n += 1
                yield sample
            want = (expected or {}).get(shard["url"])
            if want is not None and n < want:
                tracker.record(
                    "<shard end>",
                    shard["url"],
                    f"shard ended after {n} of the {want} samples its manifest lists (corrupt or truncated tar)",
                    count=want - n,
                )
            elif want is not None and n > want:  # the manifest is stale: written before the shard was changed
                tracker.record(
                    "<shard end>",
                    shard["url"],
                    f"shard holds {n} samples but its manifest lists {want} (a shard rewritten or added to after "
                    "its manifest: rewrite the shard set with the command that made it)",
                    count=n - want,
                )

    return stage


PAD_KEY = "__pad__"


class HeldOutShare:
    """A held-out set's split across processes and loader workers that gives every rank the same number of
    batches, whatever the number of shards.

    Held-out sets are small and often one shard per source, so splitting them by shard leaves ranks without a
    batch; a rank that runs fewer validation forwards than the others waits in a collective (DDP's buffer
    broadcast, a ``sync_dist`` log, FSDP's parameter gathers, the metrics callback's gather) that the others
    never reach. Here every (rank, worker) slot reads the whole stream in its fixed order and keeps items
    ``i % slots == slot``; at the end it knows the total ``n`` (the same on every slot: the data and its order
    are) and, with several processes, tops its share up to ``ceil(n / slots)`` with padding items (``pad`` of
    the first item, with key :data:`PAD_KEY`) that the stages leave out of losses, metrics and predictions. The
    price is that every slot decodes the whole held-out set (small by nature); what each scores is its share.
    """

    def __init__(self, rank: int, world_size: int, pad: Callable[[Any], Any]) -> None:
        self.rank, self.world_size, self.pad = rank, world_size, pad

    def __call__(self, src: Iterator[Any]) -> Iterator[Any]:
        info = get_worker_info()
        worker, n_workers = (info.id, info.num_workers) if info else (0, 1)
        slots, slot = self.world_size * n_workers, self.rank * n_workers + worker
        n = mine = 0
        first = None
        for item in src:
            if first is None:
                first = item
            if n % slots == slot:
                mine += 1
                yield item
            n += 1
        if self.world_size > 1 and first is not None:
            for _ in range(-(-n // slots) - mine):
                yield self.pad(first)


def is_pad(key: str) -> bool:
    """Whether a batch item is :class:`HeldOutShare` padding (left out of losses, metrics and predictions)."""
    return key == PAD_KEY


def real_count(keys: list[str]) -> int:
    """Items of a batch (its ``key`` list) that are not :class:`HeldOutShare` padding: the weight of its loss."""
    return sum(not is_pad(k) for k in keys)


def shard_pipeline(
    urls: list[str],
    *,
    tracker: BadDataTracker,
    decode: Callable[[dict[str, Any]], Any],
    resample: bool,
    shuffle_buffer: int,
    seed: int,
    post: list[Callable] | None = None,
    expected: dict[str, int] | None = None,
    decode_chunk: int = 1,
    held_out: HeldOutShare | None = None,
):
    """``wds.DataPipeline``: shards -> split by node and worker (or resampled) -> samples -> decode.

    ``post`` stages run after decoding (e.g. cutting episodes into windows), before the shuffle.
    ``expected`` maps shard urls to their sample counts (from the manifests) to detect truncation.
    ``decode_chunk`` samples are read, then decoded, at a time (see :func:`decode_stage`).
    ``held_out`` (a held-out set, read once in order): every process and worker reads all shards and keeps its
    balanced, padded share of the items instead (see :class:`HeldOutShare`).
    """
    import webdataset as wds

    if held_out is not None:
        if resample or shuffle_buffer:
            raise ConfigError("a held-out set is read once, in order: no resampling or shuffling")
        return wds.DataPipeline(
            wds.SimpleShardList(urls),
            read_shards(tracker, expected),
            decode_stage(decode, tracker, decode_chunk),
            *(post or []),
            held_out,
        )
    if resample:
        # Each rank and worker draws shards with replacement from its own seeded stream: a function of
        # ``seed`` (rank included by the caller), the epoch and torch's seed in this process (set by
        # seed_everything in the main process, derived from it in each loader worker), never of the clock.
        stages: list = [
            wds.ResampledShards(urls, seed=seed, deterministic=True, worker_seed=torch.initial_seed)
        ]
    else:
        stages = [wds.SimpleShardList(urls), wds.split_by_node, wds.split_by_worker]
        if shuffle_buffer:
            stages.insert(1, wds.shuffle(len(urls), rng=random.Random(seed)))
    stages.append(read_shards(tracker, expected))
    stages.append(decode_stage(decode, tracker, decode_chunk))
    stages.extend(post or [])
    if shuffle_buffer:
        stages.append(
            wds.shuffle(shuffle_buffer, initial=min(shuffle_buffer, 100), rng=random.Random(seed + 1))
        )
    return wds.DataPipeline(*stages)


@dataclass
class Source:
    """One data source of a mixture: a shard set (directory, glob or brace pattern) and its weight.

    ``name``, when given, replaces the samples' own source label (metrics are reported per source).
    ``answer_mode`` (VQA sources only): ``slow`` makes every answer of this source generalist dialogue (next-token
    targets, scored as slow reasoning), whatever the samples' own mode; unset keeps the data module's.
    """

    shards: str
    weight: float = 1.0
    name: str | None = None
    answer_mode: Literal["sample", "slow"] | None = None


_frozen_in: int | None = None


def _freeze_inherited_objects() -> None:
    """In a dataloader worker, moves the objects it started with out of the garbage collector's reach.

    A forked worker inherits the parent's ~0.5 M Python objects (torch, the tokenizer, ...); the
    collector's passes over them cost ~20 us a VQA sample and copy the shared pages they touch. They
    live as long as the worker, so ``gc.freeze`` (once per worker process) loses nothing.
    """
    global _frozen_in
    if _frozen_in != os.getpid():
        _frozen_in = os.getpid()
        gc.freeze()


class _Seed:
    """A constant worker seed for ``wds.ResampledShards`` (a picklable callable)."""

    def __init__(self, value: int) -> None:
        self.value = value

    def __call__(self) -> int:
        return self.value


class Mixture(IterableDataset):
    """Draws from several pipelines with probabilities proportional to their weights.

    ``samples_per_epoch`` is the epoch length of one rank; each dataloader worker yields its share.
    """

    def __init__(
        self,
        pipelines: list,
        weights: list[float],
        samples_per_epoch: int | None,
        seed: int = 0,
        world_size: int = 1,
        rank: int = 0,
    ) -> None:
        super().__init__()
        if len(pipelines) != len(weights) or not pipelines:
            raise ConfigError("a mixture needs one weight per source and at least one source")
        if any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ConfigError(f"mixture weights must be >= 0 with a positive sum, got {weights}")
        self.pipelines = pipelines
        self.weights = [w / sum(weights) for w in weights]
        self.samples_per_epoch = samples_per_epoch
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.epoch = 0
        # the run's seed (seed_everything sets torch's in the main process; a resumed run sets the same)
        self.base_seed = torch.initial_seed() & 0x7FFFFFFF

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _reseed(self, worker: int) -> None:
        """Every random stream of the pipelines (shard draws, shuffle buffers) as a function of (seed, the run's
        seed, epoch, rank, worker) alone, not of the process's RNG state or of how many epochs this process has
        run: a run resumed at epoch E reads epoch E's samples, not epoch 0's again."""
        import webdataset as wds

        run = (self.seed, self.base_seed, self.epoch)
        for i, p in enumerate(self.pipelines):
            # stages before the split over ranks and workers (the shard list's shuffle) must draw the same on
            # every process; those after it, each its own. Resampled shards are each rank's and worker's own draw
            # from the start: with one seed for the stages after it, ranks that drew the same shard (always, from
            # a one-shard set) read the same samples in the same order
            shared = True
            for j, stage in enumerate(getattr(p, "pipeline", ())):
                if (
                    stage is wds.split_by_node
                    or stage is wds.split_by_worker
                    or isinstance(stage, wds.ResampledShards)
                ):
                    shared = False
                own = (*run, self.rank, worker, i, j)  # ints only: hash() of a str differs per process
                if isinstance(stage, wds.ResampledShards):
                    stage.epoch = -1  # it counts its own iterations from here; the epoch is in its seed
                    stage.worker_seed = _Seed(hash(own) & 0x7FFFFFFF)
                rng = getattr(stage, "kw", {}).get("rng")
                if isinstance(rng, random.Random):  # wds.shuffle (of the shard list, or a sample buffer)
                    rng.seed(hash((*run, i, j) if shared else own))

    def __iter__(self):
        info = get_worker_info()
        worker, n_workers = (info.id, info.num_workers) if info else (0, 1)
        if info is not None:
            _freeze_inherited_objects()
        self._reseed(worker)
        rng = random.Random(hash((self.seed, self.epoch, self.rank, worker)))
        its = [iter(p) for p in self.pipelines]
        # a weight-0 source is never drawn, also once the others are exhausted (a one-pass epoch)
        alive = [i for i in range(len(its)) if self.weights[i] > 0]
        if self.samples_per_epoch is None:
            limit = None
        else:
            limit = self.samples_per_epoch // n_workers + (worker < self.samples_per_epoch % n_workers)
        n = 0
        while alive and (limit is None or n < limit):
            i = (
                rng.choices(alive, weights=[self.weights[j] for j in alive])[0]
                if len(alive) > 1
                else alive[0]
            )
            try:
                yield next(its[i])
                n += 1
            except StopIteration:
                alive.remove(i)
        self.epoch += 1

    def __len__(self) -> int:
        if self.samples_per_epoch is None:
            raise TypeError("an unbounded mixture has no length; set samples_per_epoch")
        return self.samples_per_epoch


def to_torch(batch: Any) -> Any:
    """numpy arrays in a (nested) batch -> torch tensors, zero-copy."""
    if isinstance(batch, np.ndarray):
        return torch.from_numpy(batch)
    if isinstance(batch, dict):
        return {k: to_torch(v) for k, v in batch.items()}
    if isinstance(batch, list | tuple) and batch and isinstance(batch[0], np.ndarray):
        return type(batch)(to_torch(v) for v in batch)
    return batch


def trainer_epoch(datamodule: Any) -> Callable[[], int | None]:
    """``Loader(epoch=...)`` for a data module: its trainer's current epoch (restored on resume), None without
    one."""

    def epoch() -> int | None:
        trainer = getattr(datamodule, "trainer", None)
        return trainer.current_epoch if trainer is not None else None

    return epoch


class Loader(DataLoader):
    """A DataLoader whose workers hand numpy batches back, turned into tensors in the main process.

    A torch tensor leaves a worker through a shared-memory segment of its own (~0.8 ms each here); a
    batch of ten small tensors cost 8 ms that way, against 0.4 ms for the same arrays pickled as numpy.

    ``finalize``, if given, maps each numpy batch in the main process before it becomes tensors: a
    collate function can hand back a compact form (e.g. uint8 images, a quarter of the bytes of their
    float32 pixel values) and ``finalize`` expand it, where the copy through the worker's pipe would
    cost more than the expansion.
    """

    def __init__(
        self,
        *args: Any,
        finalize: Callable[[Any], Any] | None = None,
        epoch: Callable[[], int | None] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.finalize = finalize
        self.epoch = epoch

    def __iter__(self):
        # the trainer's epoch (restored on resume) keys the dataset's random streams (Mixture.set_epoch); set
        # before the workers start, which take a copy of the dataset
        epoch = self.epoch() if self.epoch is not None else None
        if epoch is None:  # no trainer: count this loader's passes
            epoch = self._passes = getattr(self, "_passes", -1) + 1
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        for batch in super().__iter__():
            yield to_torch(batch if self.finalize is None else self.finalize(batch))
