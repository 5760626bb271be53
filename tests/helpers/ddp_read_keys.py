"""Run by tests/test_distributed.py: 2-process DDP (gloo, CPU) reading a VQA shard set once.

Each rank writes the sample keys it validated on to ``<out>/rank<k>.json``.
"""

import json
import sys

import lightning as L
import torch

from motvla.data import Source, VQADataModule


class KeyRecorder(L.LightningModule):
    def __init__(self, out: str) -> None:
        super().__init__()
        self.out = out
        self.keys: list[str] = []
        self.layer = torch.nn.Linear(1, 1)

    def validation_step(self, batch, batch_idx):
        self.keys.extend(batch["key"])

    def on_validation_epoch_end(self):
        with open(f"{self.out}/rank{self.global_rank}.json", "w") as f:
            json.dump(self.keys, f)


if __name__ == "__main__":
    shards, out = sys.argv[1], sys.argv[2]
    dm = VQADataModule(
        train=[Source(shards)],
        val=[Source(shards)],
        batch_size=4,
        num_workers=2,
        resample=False,
        samples_per_epoch=None,
    )
    trainer = L.Trainer(
        accelerator="cpu",
        devices=2,
        strategy="ddp",
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.validate(KeyRecorder(out), datamodule=dm)
