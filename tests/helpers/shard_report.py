"""A callback for tests/test_distributed.py: what each process holds after a few steps under a strategy.

Writes ``<out>/rank<k>.json``: :func:`motvla.train.strategies.held_by_process` (parameter elements this process holds:
ZeRO-3 partitions, FSDP2 shards or whole tensors; the model's total, trainable totals; optimizer-state elements
it holds), the precision, the training losses it logged and a digest of each batch it trained on (which samples
a process read, comparable between runs).
"""

import hashlib
import json
from pathlib import Path

import lightning as L
import torch

from motvla.train.strategies import held_by_process


class ShardReport(L.Callback):
    def __init__(self, out: str) -> None:
        self.out = out
        self.losses: list[float] = []
        self.batches: list[str] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        self.losses.append(float(loss.detach().float()))
        h = hashlib.sha1()
        for k in sorted(batch):
            if isinstance(batch[k], torch.Tensor):
                h.update(batch[k].detach().float().cpu().numpy().tobytes())
        self.batches.append(h.hexdigest()[:16])

    def on_train_end(self, trainer, pl_module) -> None:
        # stage 1 trains its MoTVLA (`model`), stage 2 its action expert (`expert`)
        model = next(
            getattr(pl_module, a) for a in ("model", "expert") if getattr(pl_module, a, None) is not None
        )
        for m in model.modules():  # FSDP2 leaves the root unit gathered after a forward: what is held at rest
            if hasattr(m, "reshard") and hasattr(m, "unshard"):
                m.reshard()
        report = {
            "world_size": trainer.world_size,
            "precision": str(trainer.precision),
            **held_by_process(model, trainer.optimizers[0]),
            "losses": self.losses,
            "batches": self.batches,
            "global_step": trainer.global_step,
            "built_into_shards": getattr(pl_module, "built_into_shards", None),
        }
        Path(self.out).mkdir(parents=True, exist_ok=True)
        (Path(self.out) / f"rank{trainer.global_rank}.json").write_text(json.dumps(report))
