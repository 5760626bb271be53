"""A run stopped by SIGTERM (a scheduler's preemption or time limit, ``kill``) keeps its last step.

Lightning turns SIGTERM into an exception after the current batch (all ranks at the same step: rank 0
broadcasts it), and saves nothing. :class:`CheckpointOnSigterm` writes ``last.ckpt`` into the checkpoint
directory there, so ``--ckpt_path last`` resumes from the step the run was stopped at rather than from the
last periodic checkpoint. A second SIGTERM during the save, or a collective that does not complete (see
:func:`motvla.train.distributed.deadline`), ends the process without it; the previous checkpoint stays intact (writes
are atomic).
"""

from __future__ import annotations

from pathlib import Path

import lightning as L


class CheckpointOnSigterm(L.Callback):
    """Saves ``last.ckpt`` when SIGTERM stops training (see the module docstring)."""

    def __init__(self) -> None:
        self.saved: Path | None = None

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        from lightning.pytorch.utilities.exceptions import SIGTERMException
        from lightning.pytorch.utilities.rank_zero import rank_zero_warn

        from motvla.train.distributed import deadline

        if not isinstance(exception, SIGTERMException) or trainer.state.fn != "fit":
            return
        ckpt = trainer.checkpoint_callback
        if ckpt is None or ckpt.dirpath is None:
            rank_zero_warn("SIGTERM: no checkpoint directory (no ModelCheckpoint); nothing saved")
            return
        path = Path(ckpt.dirpath) / f"{ckpt.CHECKPOINT_NAME_LAST}{ckpt.FILE_EXTENSION}"
        with deadline("saving the checkpoint after SIGTERM"):
            trainer.save_checkpoint(path)
        self.saved = path
        rank_zero_warn(
            f"SIGTERM: stopped after step {trainer.global_step}; saved {path}. Resume with --ckpt_path last."
        )
