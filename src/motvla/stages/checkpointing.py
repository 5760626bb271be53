"""Checkpoint helpers shared by the stages: atomic writes and the frozen-base fingerprint."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO


class AtomicCheckpointIO(TorchCheckpointIO):
    """Writes a checkpoint to a temporary file in the same directory and renames it into place.

    A run killed while saving leaves the previous checkpoint intact instead of a truncated file.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        torch.save(checkpoint, tmp)
        os.replace(tmp, path)

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict[str, Any]:
        try:
            return super().load_checkpoint(path, map_location=map_location, weights_only=False)
        except FileNotFoundError:
            raise
        except Exception as e:
            raise RuntimeError(
                f"cannot read the checkpoint {path} ({type(e).__name__}: {e}); it is corrupt or truncated. "
                "Resume from an earlier one (the checkpoint directory keeps the last ones) or start afresh."
            ) from e


def fingerprint(named_tensors: list[tuple[str, torch.Tensor]]) -> str:
    """sha256 over the names, shapes, dtypes and bytes of tensors (the frozen base's identity)."""
    h = hashlib.sha256()
    for name, t in named_tensors:
        t = t.detach()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.contiguous().cpu().view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()
