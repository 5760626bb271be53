"""The optimiser both stages use: AdamW (no weight decay on vectors) with linear warm-up then cosine decay; under a
DeepSpeed configuration that offloads the optimizer, DeepSpeed's own CPU Adam in AdamW mode (the pairing its engine
requires: it refuses a torch optimizer there)."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch

from motvla.core.errors import ConfigError, DivergedError, MissingExtraError


def adamw_warmup_cosine(
    params: Iterable[torch.nn.Parameter],
    *,
    lr: float,
    betas: tuple[float, float],
    weight_decay: float,
    warmup_steps: int,
    total_steps: int | None,
    min_lr_ratio: float,
    trainer_max_steps: int = -1,
    cpu_adam: bool = False,
) -> dict:
    """Lightning's ``configure_optimizers`` dict: the schedule decays to ``min_lr_ratio * lr`` over ``total_steps``
    (default: the trainer's ``max_steps``), stepped per optimiser step. ``cpu_adam``: DeepSpeed's CPU Adam (AdamW
    mode, the same update) instead of torch's, for a ZeRO configuration that offloads the optimizer
    (:func:`offloads_optimizer`)."""
    params = list(params)
    # by the whole shape: a ZeRO-3 partition's tensor is flat and empty, its ds_shape the parameter's
    decay = [p for p in params if len(getattr(p, "ds_shape", p.shape)) >= 2]
    no_decay = [p for p in params if len(getattr(p, "ds_shape", p.shape)) < 2]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    opt = (
        deepspeed_cpu_adam(groups, lr, tuple(betas))
        if cpu_adam
        else torch.optim.AdamW(groups, lr=lr, betas=tuple(betas))
    )
    total = total_steps or (trainer_max_steps if trainer_max_steps > 0 else None)
    if total is None:
        raise ConfigError("set model.total_steps or trainer.max_steps: the cosine schedule needs a length")

    def lr_lambda(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / max(1, warmup_steps)
        progress = min(1.0, (step - warmup_steps) / max(1, total - warmup_steps))
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def offloads_optimizer(strategy: object) -> bool:
    """Whether ``strategy`` is DeepSpeed's with the optimizer offloaded (``zero_optimization.offload_optimizer``
    on ``cpu`` or ``nvme``: the JSON file's or Lightning's ``offload_optimizer`` argument, which fills the same
    key)."""
    config = getattr(strategy, "config", None)
    if not isinstance(config, dict):  # only DeepSpeed's strategy has a DeepSpeed config
        return False
    offload = (config.get("zero_optimization") or {}).get("offload_optimizer") or {}
    return isinstance(offload, dict) and offload.get("device") in ("cpu", "nvme")


def deepspeed_cpu_adam(groups: list[dict], lr: float, betas: tuple[float, float]) -> torch.optim.Optimizer:
    """DeepSpeed's CPU Adam in AdamW mode (decoupled weight decay, as ``torch.optim.AdamW``). Its C++ op is
    compiled on first use (about a minute, g++ and ninja) and cached in ``TORCH_EXTENSIONS_DIR``; where it cannot
    be built the error says how to fix it."""
    try:
        from deepspeed.ops.adam import DeepSpeedCPUAdam

        return DeepSpeedCPUAdam(groups, lr=lr, betas=betas, adamw_mode=True)
    except ImportError as e:
        raise MissingExtraError(
            f"the DeepSpeed configuration offloads the optimizer, which needs DeepSpeed's CPU Adam ({e}): install "
            "the deepspeed extra (pip install -e '.[deepspeed]')"
        ) from e
    except Exception as e:  # the op's JIT build (a compiler, ninja or a header missing)
        raise ConfigError(
            "the DeepSpeed configuration offloads the optimizer, which needs DeepSpeed's CPU Adam op, and it could "
            f"not be built here ({type(e).__name__}: {e}). Install a C++ compiler and ninja (apt-get install -y g++ "
            "ninja-build; pip install ninja) and rerun (the op is built once, into TORCH_EXTENSIONS_DIR), or use a "
            "strategy without optimizer offload (configs/strategy/deepspeed_zero3.yaml)."
        ) from e


def check_finite_loss(loss: torch.Tensor, step: int, batch_keys: list[str] | None = None) -> None:
    """Stops training on a NaN or infinite loss, before the optimiser writes it into the weights: the run ends
    with an error and the checkpoints already written stay as they were (none is saved on an exception)."""
    if not bool(torch.isfinite(loss.detach())):
        where = (
            f" (batch samples {batch_keys[:4]}{' ...' if len(batch_keys) > 4 else ''})" if batch_keys else ""
        )
        raise DivergedError(
            f"the training loss is {float(loss)} at step {step}{where}: non-finite data, or a learning rate too high "
            "for this model. Nothing was updated and the last checkpoint is intact; check the data "
            "(`motvla data inspect`), lower the learning rate, and resume with --ckpt_path last."
        )


def _sample_list(batch_keys: list[str] | None) -> str:
    if not batch_keys:
        return ""
    return f" (batch samples {batch_keys[:4]}{' ...' if len(batch_keys) > 4 else ''})"


def check_finite_grads(
    named_params: Iterable[tuple[str, torch.nn.Parameter]], step: int, batch_keys: list[str] | None = None
) -> None:
    """Stops training when a gradient holds NaN or inf (with a finite loss: an overflow in the backward pass),
    before the optimiser step writes it into the weights. Called from the stages' ``on_before_optimizer_step``
    (after backward and, with several devices, the gradient all-reduce; before clipping, which would turn inf
    into NaN everywhere): the run ends with an error naming the step, the first parameters whose gradients are
    non-finite and the batch's samples, nothing is updated, and no checkpoint is written after it.

    One fused norm per parameter group is checked first (no copy of the gradients); only when that is not
    finite are the parameters looked at one by one, so a finite gradient whose norm overflows is not refused.
    """
    named = [(n, p.grad) for n, p in named_params if p.grad is not None]
    # FSDP2 shards the gradients (DTensors): each process checks its shard, and all agree on the verdict below
    sharded = any(hasattr(g, "to_local") for _, g in named)
    named = [(n, g.to_local() if hasattr(g, "to_local") else g) for n, g in named]
    named = [(n, g) for n, g in named if g.numel()]
    bad: list[str] = []
    if named:
        grads = [g.detach() for _, g in named]
        norms = torch._foreach_norm(grads)
        if not bool(torch.isfinite(torch.stack([n.float() for n in norms])).all()):
            bad = [n for n, g in named if not bool(torch.isfinite(g).all())]
    if sharded and torch.distributed.is_initialized():
        flag = torch.tensor([float(bool(bad))], device=named[0][1].device if named else "cpu")
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        if flag.item() and not bad:
            bad = ["(in another process's shard)"]
    if not bad:
        return
    raise DivergedError(
        f"the gradients of {len(bad)} parameter(s) hold NaN or inf at step {step}{_sample_list(batch_keys)}, "
        f"first {bad[:5]}{' ...' if len(bad) > 5 else ''} (the loss was finite): an overflow in the backward "
        "pass, non-finite data, or a learning rate too high for this model. The optimiser did not step and the "
        "last checkpoint is intact; check the data (`motvla data inspect`), lower the learning rate or use fp32 "
        "precision, and resume with --ckpt_path last."
    )
