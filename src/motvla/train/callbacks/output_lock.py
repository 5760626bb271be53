"""One training run per checkpoint directory: an :class:`~motvla.core.files.OutputLock` held while ``fit`` runs.

Two runs writing one checkpoint directory (the same config started twice, or a resume while the first run
is still going) would overwrite each other's ``last.ckpt`` and step checkpoints, and both would report
success. With this callback the second run stops at setup with an error naming the first (pid, host,
command, start time); a lock left by a run that died on this host is taken over automatically.
"""

from __future__ import annotations

import os
from typing import Any

from lightning.pytorch.callbacks import Callback, ModelCheckpoint

from motvla.core.files import OutputLock, OutputLockedError


def checkpoint_dir(cb: ModelCheckpoint, trainer: Any) -> str:
    """Where ``cb`` will write, by Lightning's rule (its ``dirpath``, else ``<logger dir>/<name>/<version>``
    or ``<default_root_dir>``, plus ``checkpoints``): this callback's setup runs before the checkpoint
    callbacks' own, which resolve it."""
    if cb.dirpath is not None:
        return str(cb.dirpath)
    if trainer.loggers:
        logger = trainer.loggers[0]
        save_dir = logger.save_dir if logger.save_dir is not None else trainer.default_root_dir
        version = logger.version if isinstance(logger.version, str) else f"version_{logger.version}"
        return os.path.join(save_dir, str(logger.name), version, "checkpoints")
    return os.path.join(trainer.default_root_dir, "checkpoints")


class OutputDirLock(Callback):
    """Locks the run's checkpoint directories from ``setup("fit")`` to ``teardown`` (global rank 0 only).

    The other ranks learn rank 0's outcome (a broadcast), so a refused run stops on every rank instead of
    leaving them waiting at a barrier. Remote checkpoint paths (``s3://`` and the like) are not locked.
    """

    def __init__(self, dirpath: str | None = None) -> None:
        """
        Args:
            dirpath: the directory to lock; default: every ModelCheckpoint's directory.
        """
        self.dirpath = dirpath
        self.locks: list[OutputLock] = []

    def directories(self, trainer: Any) -> list[str]:
        """The local directories this run writes checkpoints into."""
        if self.dirpath is not None:
            dirs = [self.dirpath]
        else:
            dirs = [checkpoint_dir(cb, trainer) for cb in trainer.checkpoint_callbacks]
        out: list[str] = []
        for d in dirs:
            if "://" not in d and d not in out:
                out.append(d)
        return out

    def setup(self, trainer: Any, pl_module: Any, stage: str) -> None:
        if stage != "fit":
            return
        refused = None
        if trainer.is_global_zero:
            try:
                for d in self.directories(trainer):
                    lock = OutputLock(d, what="motvla fit (checkpoints)")
                    lock.acquire()
                    self.locks.append(lock)
            except OutputLockedError as e:
                self._release()
                refused = str(e)
        refused = trainer.strategy.broadcast(refused, src=0)
        if refused is not None:
            raise OutputLockedError(refused)

    def teardown(self, trainer: Any, pl_module: Any, stage: str) -> None:
        if stage == "fit":
            self._release()

    def on_exception(self, trainer: Any, pl_module: Any, exception: BaseException) -> None:
        self._release()  # Lightning calls on_exception, not teardown, when a run fails

    def _release(self) -> None:
        while self.locks:
            self.locks.pop().release()
