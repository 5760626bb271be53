"""A callback for tests/test_distributed.py: what each process holds after a few steps under a strategy.

Writes ``<out>/rank<k>.json``: the parameter elements this process holds (ZeRO-3 partitions, FSDP2 shards,
or whole tensors), the model's total, the trainable and frozen totals, the optimizer-state elements this
process holds, and the training losses it logged.
"""

import json
from pathlib import Path

import lightning as L
import torch


def _local(t):
    """The part of ``t`` this process holds: a ZeRO-3 partition, an FSDP2 shard (the DTensor's local tensor) or
    the whole tensor."""
    return t.ds_tensor if hasattr(t, "ds_tensor") else (t.to_local() if hasattr(t, "to_local") else t)


def _state(opt) -> tuple[int, int]:
    """(elements, bytes) of the optimizer state (AdamW's moments) this process holds."""
    inner = getattr(opt, "optimizer", opt)  # DeepSpeed wraps torch's optimizer
    n = b = 0
    for st in inner.state.values():
        for t in st.values():
            if torch.is_tensor(t) and t.dim() > 0:
                n += _local(t).numel()
                b += _local(t).numel() * t.element_size()
    return n, b


def _full_numel(p) -> int:
    if hasattr(p, "ds_numel"):
        return p.ds_numel
    return p.numel()  # a DTensor's numel is the global one


class ShardReport(L.Callback):
    def __init__(self, out: str) -> None:
        self.out = out
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        self.losses.append(float(loss.detach().float()))

    def on_train_end(self, trainer, pl_module) -> None:
        # stage 1 trains its MoTVLA (`model`), stage 2 its action expert (`expert`)
        model = next(
            getattr(pl_module, a) for a in ("model", "expert") if getattr(pl_module, a, None) is not None
        )
        for m in model.modules():  # FSDP2 leaves the root unit gathered after a forward: what is held at rest
            if hasattr(m, "reshard") and hasattr(m, "unshard"):
                m.reshard()
        params = list(model.parameters())
        report = {
            "world_size": trainer.world_size,
            "local_params": sum(_local(p).numel() for p in params),
            "local_param_bytes": sum(_local(p).numel() * p.element_size() for p in params),
            "precision": str(trainer.precision),
            "total_params": sum(_full_numel(p) for p in params),
            "trainable_params": sum(_full_numel(p) for p in params if p.requires_grad),
            "optimizer_state": _state(trainer.optimizers[0])[0],
            "optimizer_bytes": _state(trainer.optimizers[0])[1],
            "losses": self.losses,
            "global_step": trainer.global_step,
        }
        Path(self.out).mkdir(parents=True, exist_ok=True)
        (Path(self.out) / f"rank{trainer.global_rank}.json").write_text(json.dumps(report))
