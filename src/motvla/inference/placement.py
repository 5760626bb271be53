"""Where a model acts or reasons, and in what precision: ``--device auto|cpu|cuda|cuda:N`` and ``--dtype
auto|fp32|bf16|fp16`` of every inference command, resolved once here.

``auto`` device: this process's GPU (``LOCAL_RANK`` under a launcher) when there is one, else the CPU. ``auto``
dtype: bf16 where the device computes it natively (a GPU with bf16, a CPU with AVX512-BF16 / AMX / Arm BF16),
fp32 elsewhere (a bf16 matmul on a CPU without it was measured 48x slower than fp32), as the stages decide their
precision. Casting keeps integer buffers (positions, token ids) as they are; fingerprints of loaded weights are taken
before the cast, so a policy in bf16 still recognises the backbone it was trained on."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from motvla.core.errors import ConfigError
from motvla.core.hardware import native_bf16
from motvla.core.names import DType

DTYPES = {
    "fp32": torch.float32,
    "float32": torch.float32,
    "bf16": torch.bfloat16,
    "bfloat16": torch.bfloat16,
    "fp16": torch.float16,
    "float16": torch.float16,
}


@dataclass(frozen=True)
class Placement:
    """A device and a floating dtype (:func:`placement` resolves them from the commands' spellings)."""

    device: torch.device
    dtype: torch.dtype

    def place(self, module: torch.nn.Module) -> torch.nn.Module:
        """``module`` moved to the device with its floating parameters and buffers in the dtype."""
        return module.to(device=self.device, dtype=self.dtype)

    def __str__(self) -> str:
        return f"{self.device} {str(self.dtype).removeprefix('torch.')}"


CPU_FP32 = Placement(torch.device("cpu"), torch.float32)
"""Where the Python API builds unless told otherwise (what it always did)."""


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count())
        return torch.device("cpu")
    try:
        d = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"--device {device!r} is not a device: use auto, cpu, cuda or cuda:N ({e})") from e
    if d.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"--device {device}: this machine has no CUDA GPU torch can use; use --device cpu (or auto)"
            )
        if d.index is not None and d.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {device}: this machine has {torch.cuda.device_count()} GPU(s)")
    elif d.type != "cpu":
        raise ConfigError(f"--device {device!r}: motvla places models on cpu or cuda")
    return d


def resolve_dtype(dtype: str | torch.dtype, device: torch.device) -> torch.dtype:
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype == "auto":
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
        return torch.bfloat16 if native_bf16() else torch.float32
    if dtype not in DTYPES:
        raise ConfigError(f"--dtype {dtype!r}: use one of auto, fp32, bf16, fp16")
    return DTYPES[dtype]


def placement(device: str | torch.device = "auto", dtype: str | torch.dtype = "auto") -> Placement:
    """The :class:`Placement` that ``--device`` / ``--dtype`` name (``auto``: see the module's docstring)."""
    d = resolve_device(device)
    return Placement(d, resolve_dtype(dtype, d))


def precision_dtype(precision: str | int | None) -> torch.dtype:
    """The floating dtype a Lightning precision computes in (``bf16-mixed`` and ``bf16-true``: bf16; ``16-mixed``:
    fp16; ``32-true`` and the rest: fp32): what a run's rollout policy acts in."""
    p = str(precision or "32")
    if p.startswith("bf16"):
        return torch.bfloat16
    if p.startswith("16"):
        return torch.float16
    return torch.float32


__all__ = [
    "CPU_FP32",
    "DTYPES",
    "DType",
    "Placement",
    "placement",
    "precision_dtype",
    "resolve_device",
    "resolve_dtype",
]
