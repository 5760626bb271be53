"""Stage-1 step time and padding waste with and without length buckets, on the CPU (#35).

    python benchmarks/length_buckets.py [--shards DIR] [--steps 12] [--batch-size 16] [--buckets 64,128,256,512]

Pads every batch of the same VQA stream either to its own longest row (``length_buckets: null``, what an eager
attention wants) or to the first bucket edge holding it (the DataModule's ``length_buckets``: what a compiled
attention kernel wants, one graph per edge instead of one per length; ``auto`` there is powers of two up to
``max_tokens``, the default edges here). Prints, per setting: the padded share of the tokens the model sees
(padding waste), the distinct padded lengths (graphs a compiled kernel would need) and the median stage-1 step
(debug preset, fp32, SDPA attention: the CPU's eager path) after 2 warm-up steps.

``--shards``: a VQA shard directory (default: 256 procedural samples written to a temporary directory, whose prompts
vary in length as the shipped tasks' do). On the CPU the padding buckets add is pure cost; on a GPU they are what
keeps the compiled kernel from recompiling (tests/test_attention_compile.py counts the graphs).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time


def _shards(n: int) -> str:
    from motvla.data import write_shards
    from motvla.data.formats import VQA_FORMAT
    from motvla.data.procedural import procedural_sample

    d = tempfile.mkdtemp(prefix="motvla-buckets-")
    write_shards(d, lambda i: procedural_sample(i, image_size=32), n, fmt=VQA_FORMAT, progress=False)
    return d


def _datamodule(shards: str, batch_size: int, buckets):
    from motvla.data import Source, VQADataModule

    dm = VQADataModule(train=[Source(shards)], batch_size=batch_size, num_workers=0, samples_per_epoch=None,
                       resample=False, shuffle_buffer=0, state_dim=0, length_buckets=buckets)  # fmt: skip
    dm.setup("fit")
    return dm


def measure(shards: str, batch_size: int, steps: int, buckets) -> dict:
    import lightning as L
    import torch

    from motvla.train.de_sft import DomainExpertSFT

    dm = _datamodule(shards, batch_size, buckets)
    real = padded = 0
    lengths = set()
    for i, b in enumerate(dm.train_dataloader()):
        if i == steps:
            break
        real += int(b["valid"].sum())
        padded += b["valid"].numel()
        lengths.add(b["valid"].shape[1])

    times: list[float] = []

    class Clock(L.Callback):
        def on_train_batch_start(self, *a) -> None:
            self.t0 = time.perf_counter()

        def on_train_batch_end(self, *a) -> None:
            times.append(time.perf_counter() - self.t0)

    torch.manual_seed(0)
    module = DomainExpertSFT(
        model_overrides={"state_dim": 0, "attn_backend": "sdpa"}, lr=1e-4, total_steps=steps
    )
    trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=steps, precision="32-true", logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0, num_sanity_val_steps=0, callbacks=[Clock()])  # fmt: skip
    trainer.fit(module, datamodule=_datamodule(shards, batch_size, buckets))
    return {
        "waste": 1 - real / padded,
        "lengths": sorted(lengths),
        "step_ms": statistics.median(times[2:]) * 1e3,
        "tokens_per_batch": padded / min(steps, len(times)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards", default=None)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--buckets", default="64,128,256,512", help="bucket edges (tokens), comma-separated")
    a = ap.parse_args()
    shards = a.shards or _shards(256)
    edges = [int(e) for e in a.buckets.split(",")]
    base = measure(shards, a.batch_size, a.steps, None)
    buck = measure(shards, a.batch_size, a.steps, edges)
    print(f"stage-1 step on the CPU, debug preset, batch {a.batch_size}, {a.steps} steps (median after 2)")
    print(f"{'padding':<28} {'waste':>7} {'lengths':>9} {'tokens/batch':>13} {'step ms':>9} {'ratio':>6}")
    for name, r in (("each batch its longest row", base), (f"buckets {a.buckets}", buck)):
        print(f"{name:<28} {r['waste']:>7.1%} {len(r['lengths']):>9} {r['tokens_per_batch']:>13.0f} "
              f"{r['step_ms']:>9.1f} {r['step_ms'] / base['step_ms']:>6.2f}")  # fmt: skip
    print(f"padded lengths: longest row {base['lengths']}, buckets {buck['lengths']}")


if __name__ == "__main__":
    main()
