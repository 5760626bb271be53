"""Lightning's checkpoint IO for the stages: atomic writes, and reads through :func:`read_checkpoint`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from motvla.core.files import remove_temp_files, temp_path
from motvla.inference.checkpoints import read_checkpoint


class AtomicCheckpointIO(TorchCheckpointIO):
    """Writes a checkpoint to a temporary file in the same directory and renames it into place.

    A run killed while saving leaves the previous checkpoint intact instead of a truncated file. Its temporary
    file (``.<name>.tmp-<pid>-<hex>``: no two writers share one) is removed by the next run, before its first
    save into that directory; a temporary file of a process that is still alive on this host is kept.
    """

    def __init__(self) -> None:
        super().__init__()
        self._cleaned: set[Path] = set()

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.parent not in self._cleaned:
            remove_temp_files(path.parent, "checkpoints")
            self._cleaned.add(path.parent)
        tmp = temp_path(path)
        try:
            torch.save(checkpoint, tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        os.replace(tmp, path)

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict[str, Any]:
        return read_checkpoint(path, map_location=map_location or "cpu")
