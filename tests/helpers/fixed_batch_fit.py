"""Run by tests/test_distributed.py: stage 1 trained on the same global batches on one process or on two under a
strategy fragment, so the losses can be compared.

``python fixed_batch_fit.py <strategy fragment or "single"> <devices> <out.json>``: 6 steps of the debug preset
(fp32, state token off) on 6 fixed global batches of 8 procedural VQA samples; on 2 processes rank r trains on
samples r, r + 2, ... of each. Afterwards every process computes the fast-path loss of one fixed held-out batch
(all 16 samples, the same on every process), and rank 0 writes it with the per-step training losses. Every rank
also writes its :class:`shard_report.ShardReport` to ``<out's directory>/report/rank<k>.json`` (what it holds under
the strategy), and a run under a DeepSpeed fragment saves its checkpoint directory to ``<out's directory>/ckpt``.
"""

import importlib
import json
import os
import sys
from pathlib import Path

import lightning as L
import torch
import yaml
from shard_report import ShardReport

from motvla.data.pipeline import to_torch
from motvla.data.procedural import procedural_sample
from motvla.data.vqa import VQAEncoder, collate_vqa
from motvla.model.prompting import load_tokenizer
from motvla.train.de_sft import DomainExpertSFT

ROOT = Path(__file__).parents[2]
STEPS, GLOBAL_BATCH = 6, 8
MODEL_ARGS = {"model_overrides": {"state_dim": 0}, "lr": 1e-3, "warmup_steps": 1, "total_steps": STEPS}


def strategy(name: str):
    if name == "single":
        return "auto"
    spec = yaml.safe_load((ROOT / "configs" / "strategy" / f"{name}.yaml").read_text())["trainer"]["strategy"]
    module, cls = spec["class_path"].rsplit(".", 1)
    kwargs = dict(spec.get("init_args") or {})
    if "config" in kwargs:  # the loader yields ready batches, so DeepSpeed cannot read the batch size off it
        ds = json.loads((ROOT / kwargs["config"]).read_text())
        kwargs["config"] = {**ds, "train_micro_batch_size_per_gpu": GLOBAL_BATCH // 2}
        if ds["zero_optimization"].get("stage") == 3:
            # the shipped files keep parameters under 1e5 elements whole on every process (DeepSpeed's default);
            # all of the debug preset's are that small, so partition every one to see the split
            kwargs["config"]["zero_optimization"] = {
                **ds["zero_optimization"],
                "stage3_param_persistence_threshold": 0,
            }
    return getattr(importlib.import_module(module), cls)(**kwargs)


class FixedBatches(L.LightningDataModule):
    def __init__(self) -> None:
        super().__init__()
        tok = load_tokenizer()
        enc = VQAEncoder(tok, image_size=32, num_image_tokens=16, num_queries=16, max_tokens=512, state_dim=0)
        self.pad = enc.prompts.pad_id
        samples = [enc(procedural_sample(i, split="train", image_size=32).to_wds()) for i in range(48)]
        self.global_batches = [samples[i * GLOBAL_BATCH : (i + 1) * GLOBAL_BATCH] for i in range(STEPS)]
        held = [enc(procedural_sample(i, split="val", image_size=32).to_wds()) for i in range(16)]
        self.held_out = to_torch(collate_vqa(held, self.pad))

    def train_dataloader(self):
        rank, world = self.trainer.global_rank, self.trainer.world_size
        if os.environ.get("FIXED_BATCH_SAME_HALF"):  # a control: every rank trains on the first half
            rank = 0
        batches = [to_torch(collate_vqa(b[rank::world], self.pad)) for b in self.global_batches]
        return torch.utils.data.DataLoader(batches, batch_size=None, shuffle=False)


class Recorder(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float((outputs["loss"] if isinstance(outputs, dict) else outputs).detach()))


if __name__ == "__main__":
    name, devices, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    L.seed_everything(0)
    dm = FixedBatches()
    module = DomainExpertSFT(**MODEL_ARGS)
    rec = Recorder()
    trainer = L.Trainer(
        accelerator="cpu", devices=devices, strategy=strategy(name), max_steps=STEPS, precision="32-true",
        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, limit_val_batches=0, callbacks=[rec, ShardReport(str(Path(out).parent / "report"))],
        use_distributed_sampler=False,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    if name.startswith("deepspeed"):
        trainer.save_checkpoint(Path(out).parent / "ckpt" / "last.ckpt")
    module.eval()
    with torch.no_grad():
        batch = {k: v.to(module.device) if torch.is_tensor(v) else v for k, v in dm.held_out.items()}
        loss, _ = module._fast_loss(batch)
    opt = trainer.optimizers[0]
    inner = getattr(opt, "optimizer", opt)  # DeepSpeed wraps the stage's optimizer in its ZeRO optimizer
    if trainer.is_global_zero:
        record = {"held_out_loss": float(loss), "train_losses": rec.losses, "optimizer": type(inner).__name__,
                  "model_args": MODEL_ARGS}  # fmt: skip
        Path(out).write_text(json.dumps(record))
