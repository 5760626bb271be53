"""The training progress bar counted in optimizer steps: ``train 1200/1500 steps [04:10<01:02, 4.8 steps/s]``.

motvla's stages train for ``trainer.max_steps`` on shard streams whose epochs are only a sampling length
(``samples_per_epoch``), so Lightning's own bar, which counts batches per epoch (and shows "Epoch 2/-2" without
``max_epochs``), says nothing about when a run ends. This one keeps one bar for the whole fit, at the trainer's
optimizer step against ``max_steps``, with tqdm's rate and ETA; validation bars are Lightning's. The CLI puts it in
place of Lightning's default unless a stage file names a progress bar itself or turns the bar off.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch.callbacks import TQDMProgressBar


class StepProgressBar(TQDMProgressBar):
    """One training bar over the whole fit, in optimizer steps against ``trainer.max_steps``."""

    def on_train_start(self, trainer, pl_module) -> None:
        self.train_progress_bar = self.init_train_tqdm()
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        self.train_progress_bar.reset(total=total)
        self.train_progress_bar.unit = "step"
        self.train_progress_bar.initial = trainer.global_step  # a resumed run starts where it stopped
        self.train_progress_bar.n = trainer.global_step
        self.train_progress_bar.set_description("train")

    def on_train_epoch_start(self, trainer, *_: Any) -> None:
        pass  # one bar for the fit: an epoch is a sampling length here, not a unit of progress

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        bar = self.train_progress_bar
        if bar is None or bar.disable:
            return
        step = trainer.global_step  # optimizer steps: accumulated batches count once
        if step != bar.n and (step % self.refresh_rate == 0 or step == bar.total):
            bar.n = step
            bar.set_postfix(self.get_metrics(trainer, pl_module), refresh=False)
            bar.refresh()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if self.train_progress_bar is not None and not self.train_progress_bar.disable:
            self.train_progress_bar.set_postfix(self.get_metrics(trainer, pl_module))
