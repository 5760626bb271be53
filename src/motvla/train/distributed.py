"""Collectives that cannot hang a run for ever.

A collective that one process never reaches (it crashed, or it is waiting in another collective) blocks the
others in C++, where neither Python's signal handlers nor Ctrl-C reach them; the backend's own timeout (30 min
for gloo and NCCL by default) is the only way out. :func:`deadline` guards motvla's own collectives: if the
collective has not returned after ``seconds``, a watchdog thread prints which collective on which rank timed out
and what usually causes it, then ends the process (exit code 3); the launcher, or the other ranks' broken
connections, stop the rest.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from motvla.core.errors import ConfigError

DEFAULT_SECONDS = 600.0
EXIT_CODE = 3


def world() -> tuple[int, int]:
    """(rank, world size) of the initialised process group, or (0, 1)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def timeout_seconds() -> float:
    """``MOTVLA_COLLECTIVE_TIMEOUT`` (seconds) or :data:`DEFAULT_SECONDS`."""
    raw = os.environ.get("MOTVLA_COLLECTIVE_TIMEOUT")
    if raw is None:
        return DEFAULT_SECONDS
    try:
        value = float(raw)
    except ValueError:
        raise ConfigError(f"MOTVLA_COLLECTIVE_TIMEOUT={raw!r} is not a number of seconds") from None
    if value <= 0:
        raise ConfigError(f"MOTVLA_COLLECTIVE_TIMEOUT must be > 0 seconds, got {raw!r}")
    return value


@contextmanager
def deadline(what: str, seconds: float | None = None) -> Iterator[None]:
    """Runs the block (one collective) with a deadline under a process group of several ranks; without one it
    just runs it."""
    rank, size = world()
    if size == 1:
        yield
        return
    limit = timeout_seconds() if seconds is None else seconds
    done = threading.Event()

    def watch() -> None:
        if not done.wait(limit):
            sys.stderr.write(
                f"\n[motvla] rank {rank}/{size}: {what} did not complete within {limit:g} s; another process is "
                "not taking part (it failed, was killed, or waits in a different collective, e.g. after running "
                "a different number of batches). Ending this process instead of waiting for ever; see the other "
                "ranks' output for the first error. (MOTVLA_COLLECTIVE_TIMEOUT sets the limit.)\n"
            )
            sys.stderr.flush()
            os._exit(EXIT_CODE)

    threading.Thread(target=watch, name=f"deadline:{what}", daemon=True).start()
    try:
        yield
    finally:
        done.set()
