"""Closed-loop evaluation across CPU processes: ``parallel_rollout(load_policy, env_id, seeds, workers=N)``.

The seeds are cut into contiguous chunks that ``N`` worker processes (spawned, not forked: the simulator and
torch's thread pools do not survive a fork) roll out with :func:`motvla.sim.rollout.rollout`, each worker with
its own copy of the policy (loaded once, on its first chunk) and its own simulator, and ``cores / N`` torch threads.
The episodes come back in seed order and are summarised as one rollout's; every episode is seeded by its own seed
(the environment's reset and the policy's sampling noise), so the per-episode results do not depend on how the seeds
were split. A worker that fails to load the policy or dies stops the evaluation with its error.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from motvla.core.errors import ConfigError
from motvla.sim.rollout import rollout, summarize

_POLICY: tuple[Any, Any] | None = None
"""The worker's (loader, policy): loaded by its first chunk, reloaded when a chunk brings another loader (a pool
shared by several checkpoints, ``motvla evaluate '[a.ckpt, b.ckpt]'``)."""


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _loader_key(load_policy: Callable[[], Any]) -> Any:
    """What identifies a loader across pickling: a partial's function and arguments (partials compare by
    identity, and every chunk unpickles a new one), else the loader itself."""
    if isinstance(load_policy, functools.partial):
        return (load_policy.func, load_policy.args, tuple(sorted(load_policy.keywords.items())))
    return load_policy


def rollout_chunk(
    load_policy: Callable[[], Any], env_id: str, seeds: list[int], kw: dict[str, Any]
) -> dict[str, Any]:
    global _POLICY
    key = _loader_key(load_policy)
    if _POLICY is None or _POLICY[0] != key:
        _POLICY = None  # the old policy's memory goes before the new one loads
        _POLICY = (key, load_policy())
    return rollout(_POLICY[1], env_id, seeds, progress=False, **kw)


def chunks(seeds: list[int], workers: int) -> list[list[int]]:
    """Contiguous chunks, about four per worker (a slow chunk holds up at most a quarter of a worker's share)."""
    size = max(1, -(-len(seeds) // (workers * 4)))
    return [seeds[i : i + size] for i in range(0, len(seeds), size)]


def parallel_rollout(
    load_policy: Callable[[], Any],
    env_id: str,
    seeds: Iterable[int],
    *,
    workers: int,
    max_steps: int | None = None,
    video_episodes: int = 0,
    progress: bool = True,
    threads: int | None = None,
    pool: ProcessPoolExecutor | None = None,
    target: str | None = None,
) -> dict[str, Any]:
    """:func:`motvla.sim.rollout.rollout` over ``workers`` processes (module docstring).

    Args:
        load_policy: a picklable function returning the policy (e.g. ``functools.partial(Policy.from_checkpoint,
            path, **overrides)``); each worker calls it once.
        video_episodes: the first N episodes (by seed order) are recorded, as in :func:`rollout`.
        threads: torch threads per worker (default: the machine's cores divided among the workers).
        pool: an executor made by :func:`make_pool` to reuse across tasks (its workers keep their policy).
        target: a language-steered task's target for every seed, as in :func:`rollout`.
    """
    from tqdm.auto import tqdm

    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    seeds = list(seeds)
    parts = chunks(seeds, workers)
    t0 = time.perf_counter()
    own = pool is None
    pool = pool or make_pool(workers, threads)
    done: dict[int, dict[str, Any]] = {}
    bar = tqdm(
        total=len(seeds), desc=f"rollout {env_id} ({workers} processes)", unit="episode", disable=not progress
    )
    try:
        futures = {}
        start = 0
        for i, part in enumerate(parts):
            kw = {"max_steps": max_steps, "video_episodes": max(0, min(len(part), video_episodes - start)),
                  "target": target}  # fmt: skip
            futures[pool.submit(rollout_chunk, load_policy, env_id, part, kw)] = i
            start += len(part)
        for f in as_completed(futures):
            done[futures[f]] = f.result()  # a worker's error is raised here, with its traceback
            bar.update(done[futures[f]]["episodes"])
            eps = [e for r in done.values() for e in r["per_episode"]]
            bar.set_postfix(success=f"{sum(e['success_once'] for e in eps) / len(eps):.2f}",
                            errors=sum(bool(e["error"]) for e in eps))  # fmt: skip
    finally:
        bar.close()
        if own:
            pool.shutdown(cancel_futures=True)
    ordered = [done[i] for i in range(len(parts))]
    per_episode = [e for r in ordered for e in r["per_episode"]]
    videos = [v for r in ordered for v in r["videos"]]
    return summarize(env_id, per_episode, time.perf_counter() - t0, videos)


def make_pool(workers: int, threads: int | None = None) -> ProcessPoolExecutor:
    """A spawned process pool for :func:`parallel_rollout` (``threads`` torch threads per worker, default the
    machine's cores divided among them)."""
    import multiprocessing as mp

    threads = threads or max(1, (os.cpu_count() or 1) // workers)
    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(threads,))  # fmt: skip
