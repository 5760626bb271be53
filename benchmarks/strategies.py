"""Stage-1 training under each distributed strategy against one process on the same work: per-rank step time and
memory.

    python benchmarks/strategies.py [--steps 12] [--batch-size 8] [--preset debug] [--devices 2]
        [--strategies ddp deepspeed_zero2 deepspeed_zero3 fsdp2] [--precision 32-true] [--json out.json]

Every run trains the stage-1 module as shipped (``--preset``, state token off) on the same fixed global batches
of procedural VQA (``--batch-size`` in all, split over the processes) through a Lightning ``Trainer`` with the
strategy of ``configs/strategy/<name>.yaml``. ``single`` is one process on the whole batch: the baseline. Each
run is its own launch (fresh processes), so its peak memory is its own. Per rank it reports:

- ``step_ms``: the median wall time of a training step (forward, backward, optimizer) after 2 warm-up steps;
- ``rss_MB``: the process's peak resident memory (the model is built whole on each process first, so this is
  the build's peak under every strategy: see ``held_MB`` for what training holds);
- ``held_MB``: parameters + optimizer state this process holds after training, measured on the tensors
  (:func:`motvla.train.strategies.held_by_process`); ``optim_MB`` the optimizer state alone (AdamW's moments of the
  trainable part: the frozen generalist, most of the parameters, has none).

On CPU processes (gloo) the step times measure the collectives' overhead on a small model, not GPU speed-ups.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STRATEGIES = ("ddp", "deepspeed_zero2", "deepspeed_zero3", "fsdp2")


def _strategy(name: str, micro_batch: int):
    import importlib

    import yaml

    if name == "single":
        return "auto"
    spec = yaml.safe_load((ROOT / "configs" / "strategy" / f"{name}.yaml").read_text())["trainer"]["strategy"]
    module, cls = spec["class_path"].rsplit(".", 1)
    kwargs = dict(spec.get("init_args") or {})
    if "config" in kwargs:  # ready-made batches: DeepSpeed cannot read the batch size off the loader
        kwargs["config"] = {
            **json.loads((ROOT / kwargs["config"]).read_text()),
            "train_micro_batch_size_per_gpu": micro_batch,
        }
    return getattr(importlib.import_module(module), cls)(**kwargs)


def worker(a: argparse.Namespace) -> None:
    import lightning as L
    import torch

    from motvla.data.pipeline import to_torch
    from motvla.data.procedural import procedural_sample
    from motvla.data.vqa import VQAEncoder, collate_vqa
    from motvla.model.prompting import load_tokenizer
    from motvla.train.de_sft import DomainExpertSFT
    from motvla.train.strategies import held_by_process

    class Batches(L.LightningDataModule):
        def train_dataloader(self):
            enc = VQAEncoder(load_tokenizer(), image_size=32, num_image_tokens=16, num_queries=16,
                             max_tokens=512, state_dim=0)  # fmt: skip
            rank, world = self.trainer.global_rank, self.trainer.world_size
            batches = []
            for s in range(a.steps):
                samples = [enc(procedural_sample(s * a.batch_size + i, image_size=32).to_wds())
                           for i in range(a.batch_size)]  # fmt: skip
                batches.append(to_torch(collate_vqa(samples[rank::world], enc.prompts.pad_id)))
            return torch.utils.data.DataLoader(batches, batch_size=None, shuffle=False)

    class Timer(L.Callback):
        def __init__(self) -> None:
            self.times: list[float] = []

        def on_train_batch_start(self, *args) -> None:
            self.t0 = time.perf_counter()

        def on_train_batch_end(self, *args) -> None:
            self.times.append(time.perf_counter() - self.t0)

        def on_train_end(self, trainer, pl_module) -> None:
            model = pl_module.model
            for m in model.modules():  # FSDP2 leaves the root unit gathered after a forward
                if hasattr(m, "reshard") and hasattr(m, "unshard"):
                    m.reshard()
            held = held_by_process(model, trainer.optimizers[0])
            rec = {
                "rank": trainer.global_rank,
                "step_ms": 1000 * statistics.median(self.times[2:] or self.times),
                "rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "held_MB": (held["local_param_bytes"] + held["optimizer_bytes"]) / 2**20,
                "optim_MB": held["optimizer_bytes"] / 2**20,
                **held,
            }
            (Path(a.out) / f"rank{trainer.global_rank}.json").write_text(json.dumps(rec))

    L.seed_everything(0)
    module = DomainExpertSFT(preset=a.preset, model_overrides={"state_dim": 0}, lr=1e-3, warmup_steps=1,
                             total_steps=a.steps)  # fmt: skip
    devices = 1 if a.worker == "single" else a.devices
    trainer = L.Trainer(
        accelerator="cpu", devices=devices, strategy=_strategy(a.worker, a.batch_size // devices),
        max_steps=a.steps, precision=a.precision, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
        callbacks=[Timer()], use_distributed_sampler=False,
    )  # fmt: skip
    trainer.fit(module, datamodule=Batches())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--batch-size", type=int, default=8, help="the global batch (split over the processes)")
    p.add_argument("--preset", default="debug")
    p.add_argument("--devices", type=int, default=2)
    p.add_argument("--precision", default="32-true")
    p.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    p.add_argument("--json", help="also write the figures here")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        return worker(a)
    rows = {}
    for name in ["single", *a.strategies]:
        with tempfile.TemporaryDirectory() as out:
            argv = [sys.executable, __file__, "--worker", name, "--out", out]
            for k in ("steps", "batch_size", "preset", "devices", "precision"):
                argv += [f"--{k.replace('_', '-')}", str(getattr(a, k))]
            print(f"[strategies] {name} ...", file=sys.stderr, flush=True)
            t0 = time.time()
            r = subprocess.run(argv, capture_output=True, text=True, cwd=out, env={**os.environ})
            if r.returncode != 0:
                print(r.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"{name} failed")
            rows[name] = sorted((json.loads(f.read_text()) for f in Path(out).glob("rank*.json")),
                                key=lambda x: x["rank"])  # fmt: skip
            rows[name][0]["launch_s"] = time.time() - t0
    base = rows["single"][0]
    print(f"\nstage 1, preset {a.preset}, global batch {a.batch_size}, {a.steps} steps, {a.precision}, "
          f"{a.devices} CPU processes (gloo); ratios against one process on the whole batch\n")  # fmt: skip
    print(f"{'strategy':18s} {'rank':>4s} {'step ms':>8s} {'x single':>8s} {'held MB':>8s} {'x single':>8s} "
          f"{'optim MB':>8s} {'peak RSS MB':>11s} {'params held':>12s}")  # fmt: skip
    for name, ranks in rows.items():
        for r in ranks:
            print(f"{name:18s} {r['rank']:4d} {r['step_ms']:8.0f} {r['step_ms'] / base['step_ms']:8.2f} "
                  f"{r['held_MB']:8.1f} {r['held_MB'] / base['held_MB']:8.2f} {r['optim_MB']:8.2f} {r['rss_MB']:11.0f} "
                  f"{r['local_params'] / r['total_params']:11.0%}")  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
