"""An exponential moving average of a module's weights, kept where the weights are: whole tensors (one process,
DDP, ZeRO-1/2), DeepSpeed ZeRO-3 partitions or FSDP2 shards.

The decay schedule is diffusers' ``EMAModel`` with ``use_ema_warmup`` (``decay_t = 1 - (1 + t)^-power``, capped at
``decay``; step 1 copies the weights); ``tests/test_ae_dp.py`` checks the averages against ``EMAModel``'s. Unlike
``EMAModel`` it never needs the whole weights on a process while training: each process averages the part it
holds (a ZeRO-3 partition ``p.ds_tensor``, an FSDP2 ``DTensor`` shard), in fp32 whatever the weights' dtype
(bf16 weights under DeepSpeed would round ``1 - decay`` away). :meth:`full_state` gathers the averages into whole
tensors (a collective: every process calls it), which is what a checkpoint holds, so a checkpoint resumes under
any strategy and any number of processes (:meth:`load_full_state` cuts it to this process's part).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from motvla.core.errors import CheckpointError


def _is_zero3(p: torch.Tensor) -> bool:
    return hasattr(p, "ds_tensor")


def _is_dtensor(p: torch.Tensor) -> bool:
    from torch.distributed.tensor import DTensor

    return isinstance(p, DTensor)


def local_part(p: torch.Tensor) -> torch.Tensor:
    """What this process holds of ``p``: its ZeRO-3 partition (flat, padded), its FSDP2 shard (a DTensor) or ``p``."""
    return p.ds_tensor if _is_zero3(p) else p.detach()


@torch.no_grad()
def _gather(
    names: list[str], parts: list[torch.Tensor], params: list[torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Whole CPU tensors by name from this process's ``parts`` of ``params`` (collectives under ZeRO-3 / FSDP2)."""
    out = {}
    for name, s, p in zip(names, parts, params, strict=True):
        if _is_zero3(p):
            group = p.ds_process_group
            pieces = [torch.empty_like(s) for _ in range(dist.get_world_size(group))]
            dist.all_gather(pieces, s.contiguous(), group=group)
            full = torch.cat(pieces)[: p.ds_numel].view(p.ds_shape)
        elif _is_dtensor(s):
            full = s.full_tensor()
        else:
            full = s
        out[name] = full.detach().clone().cpu()
    return out


def full_weights(module: nn.Module) -> dict[str, torch.Tensor]:
    """``module``'s parameters as whole tensors on every process, however they are sharded (a collective)."""
    named = list(module.named_parameters())
    return _gather([n for n, _ in named], [local_part(p) for _, p in named], [p for _, p in named])


def is_sharded(module: nn.Module) -> bool:
    """Whether some parameter of ``module`` is split over processes (ZeRO-3 or FSDP2)."""
    return any(_is_zero3(p) or _is_dtensor(p) for p in module.parameters())


class ShardedEMA:
    """EMA of ``module``'s parameters (every parameter, as diffusers' ``EMAModel`` given ``module.parameters()``;
    those that do not require grad are copied, not averaged).

    Build it once the parameters are laid out as they will train (after ``deepspeed.initialize`` or
    ``fully_shard``); :meth:`step` after every optimizer step.
    """

    def __init__(self, module: nn.Module, decay: float = 0.9999, power: float = 0.75) -> None:
        self.module = module
        self.decay, self.power = decay, power
        self.optimization_step = 0
        self.names = [n for n, _ in module.named_parameters()]
        with torch.no_grad():
            self.shadow = [local_part(p).float().clone() for p in module.parameters()]

    def get_decay(self, optimization_step: int) -> float:
        step = optimization_step - 1
        if step <= 0:
            return 0.0
        return min(1 - (1 + step) ** -self.power, self.decay)

    @torch.no_grad()
    def step(self) -> None:
        self.optimization_step += 1
        one_minus = 1 - self.get_decay(self.optimization_step)
        for s, p in zip(self.shadow, self.module.parameters(), strict=True):
            w = local_part(p)  # re-read every step: DeepSpeed re-points partitions into its flat buffers
            if p.requires_grad:
                s.sub_(one_minus * (s - w.float()))
            else:
                s.copy_(w)

    # ------------------------------------------------------------------ whole tensors

    def full_state(self) -> dict[str, torch.Tensor]:
        """The averages as whole tensors by parameter name, on every process (a collective under ZeRO-3 / FSDP2)."""
        return _gather(self.names, self.shadow, list(self.module.parameters()))

    @torch.no_grad()
    def load_full_state(self, state: dict[str, torch.Tensor], optimization_step: int) -> None:
        """Sets the averages from whole tensors (:meth:`full_state`'s, from any strategy), each process keeping its part."""
        from torch.distributed.tensor import distribute_tensor

        missing = [n for n in self.names if n not in state]
        if missing:
            raise CheckpointError(
                f"the checkpoint's EMA weights lack {missing[:5]} of the action expert; it was written by another "
                "expert configuration."
            )
        for i, (name, p) in enumerate(zip(self.names, self.module.parameters(), strict=True)):
            full = state[name].float()
            want = tuple(p.ds_shape if _is_zero3(p) else p.shape)
            if tuple(full.shape) != want:
                raise CheckpointError(
                    f"the checkpoint's EMA weight {name} has shape {tuple(full.shape)}, the action expert's {want}"
                )
            if _is_zero3(p):
                part = p.ds_tensor.numel()
                rank = dist.get_rank(group=p.ds_process_group)
                flat = torch.zeros(part * dist.get_world_size(p.ds_process_group))
                flat[: full.numel()] = full.flatten()
                local = flat[rank * part : (rank + 1) * part]
            elif _is_dtensor(p):
                # every process has the whole tensor, so each cuts its own shard (no scatter)
                local = distribute_tensor(full.to(p.device), p.device_mesh, p.placements, src_data_rank=None)
            else:
                local = full
            self.shadow[i] = local.to(self.shadow[i].device).clone()
        self.optimization_step = int(optimization_step)

    def state_dict(self) -> dict[str, Any]:
        """The schedule's position (the averages themselves are saved whole, from :meth:`full_state`)."""
        return {"optimization_step": self.optimization_step, "decay": self.decay, "power": self.power}
