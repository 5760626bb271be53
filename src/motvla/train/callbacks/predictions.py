"""``motvla predict`` output: every prediction record a stage's ``predict_step`` returns, as JSONL.

Stage 1 writes fast and slow reasoning per held-out sample, stage 2 the sampled action chunk per window. Each
rank writes its own file (``predictions.rank<k>.jsonl`` when there are several) into a temporary name and moves
it into place when prediction ends, so a killed run never leaves a half file under the final name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import BasePredictionWriter

from motvla.core.files import temp_path


class PredictionWriter(BasePredictionWriter):
    """Writes the records of ``predict_step`` (a list of JSON-able dicts per batch) to ``output``."""

    def __init__(self, output: str = "predictions.jsonl") -> None:
        """
        Args:
            output: the JSONL file; a relative path is under the trainer's ``default_root_dir``.
        """
        super().__init__(write_interval="batch")
        self.output = output
        self._file = None
        self._tmp: Path | None = None
        self.path: Path | None = None
        self.count = 0

    def _target(self, trainer) -> Path:
        p = Path(self.output)
        if not p.is_absolute():
            p = Path(trainer.default_root_dir) / p
        if trainer.world_size > 1:
            p = p.with_name(f"{p.stem}.rank{trainer.global_rank}{p.suffix}")
        return p

    def on_predict_start(self, trainer, pl_module) -> None:
        self.path = self._target(trainer)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_path(self.path)
        self._file = self._tmp.open("w")
        self.count = 0

    def write_on_batch_end(
        self, trainer, pl_module, prediction: Any, batch_indices, batch, batch_idx, dataloader_idx
    ) -> None:
        for record in prediction:
            self._file.write(json.dumps(record) + "\n")
            self.count += 1

    def on_predict_end(self, trainer, pl_module) -> None:
        self._file.close()
        os.replace(self._tmp, self.path)
        print(f"[motvla] {self.count} predictions -> {self.path}")
