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
from typing import Any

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


class DeviceBuild:
    """How :func:`motvla.model.loading.build` builds a whole model straight onto ``place``'s device in its dtype:
    parameters made on the meta device (buffers for real), cast there (nothing allocated), made empty on the
    device, then filled from the files one tensor at a time (each read on the CPU in its stored dtype, then copied
    and cast into place). No fp32 copy of the model ever exists on the CPU: the largest host allocation is one
    tensor of the files, or one the files leave out (queries, a connector) drawn on the CPU.

    It remembers what each state tensor was filled from (:attr:`stored`), so the fingerprint of the weights as
    they would be stored (fp32, what a CPU build holds) is taken afterwards by reading them again one at a time
    (:func:`motvla.inference.fingerprints.fingerprint`, from :meth:`stored_state`): a checkpoint's recorded hashes
    stay the same whatever device and dtype the model is built for."""

    def __init__(self, place: Placement) -> None:
        self.device, self.dtype = place.device, place.dtype
        self.used = False
        self.stored: dict[str, Any] = {}
        """State name -> a callable giving the tensor as a CPU build in fp32 holds it."""
        self.build_dtypes: dict[str, torch.dtype] = {}
        self._buffers: dict[str, torch.Tensor] = {}

    def context(self):
        from motvla.model.loading import params_on_meta

        self.used = True
        return params_on_meta()

    def place(self, model: torch.nn.Module) -> None:
        self.build_dtypes = {k: v.dtype for k, v in model.state_dict(keep_vars=True).items()}
        self._buffers = {n: b.detach().clone() for n, b in model.named_buffers()}  # computed at build (RoPE)
        ties = _ties(model)
        model.to(dtype=self.dtype)  # parameters on meta: nothing is allocated; floating buffers cast
        # each tensor empty on the device, in the dtype (to_empty unties tied parameters: retied below)
        model.to_empty(device=self.device)
        for name, first in ties:
            owner, _, attr = name.rpartition(".")
            setattr(model.get_submodule(owner) if owner else model, attr, model.get_parameter(first))
        with torch.no_grad():
            for n, b in model.named_buffers():
                b.copy_(self._buffers[n])

    @staticmethod
    def local(p: torch.Tensor) -> torch.Tensor:
        return p

    def write(self, param: torch.Tensor, value: Any) -> None:
        """``value`` (a tensor, or a LazyTensor read here in its stored dtype) copied into ``param``: moved and cast
        on the way."""
        full = value.load() if hasattr(value, "load") else value
        param.copy_(full)

    def built(
        self, model: torch.nn.Module, plan: Any, seed: int, mirrored: list[str], unloaded: list[str]
    ) -> None:
        """Records what each state tensor came from (see :attr:`stored`): the files, a draw by name
        (:meth:`motvla.model.backbone.MoTBackbone.init_tensor`, repeatable), a mirrored generalist tensor, a buffer
        computed at build; tied names share their first name's."""
        from motvla.model.loading import mirror_source

        w, buffers = plan.weights, self._buffers
        stored: dict[str, Any] = {}
        for n in buffers:
            stored[n] = (lambda v=w[n]: v.load()) if n in w else (lambda b=buffers[n]: b)
        for n in w:
            if n not in stored:
                stored[n] = lambda v=w[n]: v.load() if hasattr(v, "load") else v
        for n in unloaded:
            stored[n] = lambda n=n: model.init_tensor(n, seed)
        for n in mirrored:
            stored[n] = stored[mirror_source(n)]
        for name, first in _ties(model):
            stored[name] = stored[first]
        self.stored = stored

    def stored_state(self, names: list[str], override: dict[str, torch.Tensor] | None = None):
        """``(name, tensor)`` for each of ``names`` in order, each read (or drawn) again on the CPU and cast to the
        dtype a CPU build holds it in: the weights as :func:`motvla.inference.fingerprints.fingerprint` hashes
        them, one tensor in memory at a time. ``override``: tensors loaded over the build (a checkpoint's trained
        ones)."""
        override = override or {}
        for n in names:
            t = override[n] if n in override else self.stored[n]()
            yield n, t.detach().to("cpu", self.build_dtypes[n])


def _ties(model: torch.nn.Module) -> list[tuple[str, str]]:
    """(name, first name) for each parameter name that is another's (a tied output head)."""
    first: dict[int, str] = {}
    out = []
    for n, p in model.named_parameters(remove_duplicate=False):
        if id(p) in first:
            out.append((n, first[id(p)]))
        else:
            first[id(p)] = n
    return out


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
    "DeviceBuild",
    "Placement",
    "placement",
    "precision_dtype",
    "resolve_device",
    "resolve_dtype",
]
