"""Stage-1 training step beside its floor (a no-grad pass of the frozen generalist) and beside
backpropagating through the joint reference, on the same batch.

    python benchmarks/stage1_step.py [--preset debug] [--batch-size 16] [--iters 20] [--state-dim 25]

``--state-dim`` (default 25, as stages/de_sft.yaml) gives the model its fast-reasoning state token and
every sample a robot state; 0 benchmarks the image-only expert.

Each mode runs in a fresh process so that its peak memory is its own (peak RSS minus the RSS after the
model and batch are built; ``torch.cuda.max_memory_allocated`` on a GPU):

- ``prefix``: embed + generalist over the prefix under no_grad (the frozen part of a step; inference);
- ``fast_nograd``: the whole fast-path forward under no_grad (fast reasoning);
- ``step``: the stage-1 step: fast path, token-wise cross-entropy through the head chunked over the
  vocabulary (:func:`motvla.model.losses.linear_cross_entropy`), backward, AdamW (expert + queries);
- ``step_plain``: the same with ``lm_head`` + ``F.cross_entropy`` (``chunked_loss: false``);
- ``joint_step``: the same step (chunked loss) through the joint single-pass reference.

Goal: ``step`` <= 1.5x the no-grad forward on the CPU default. The joint-reference step uses the
same loss (the head at the target positions only); its graph spans every token, the fast path's only
the queries. Peak memory is the growth of the peak RSS past the set-up, so 0 means within what the
set-up (model, batch, allocator pools) had already touched.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile


def _batch(preset: str, batch_size: int, state_dim: int):
    from motvla.data import Source, VQADataModule, write_shards
    from motvla.data.formats import VQA_FORMAT
    from motvla.data.procedural import procedural_sample
    from motvla.model.config import preset as cfg

    c = cfg(preset)
    d = tempfile.mkdtemp(prefix="motvla-s1-")
    size = c.vision.image_size
    import numpy as np

    def make(i):
        s = procedural_sample(i, image_size=size)
        if state_dim:
            s.state = np.random.default_rng(i).normal(size=state_dim).astype(np.float32)
        return s

    write_shards(d, make, batch_size * 2, fmt=VQA_FORMAT, progress=False)
    dm = VQADataModule(
        train=[Source(d)],
        batch_size=batch_size,
        num_workers=0,
        image_size=size,
        num_image_tokens=c.vision.num_image_tokens,
        num_queries=c.num_queries,
        resample=False,
        samples_per_epoch=None,
        shuffle_buffer=0,
        state_dim=state_dim,
    )
    dm.setup()
    return next(iter(dm.train_dataloader()))


def run_mode(mode: str, preset: str, batch_size: int, iters: int, device: str, state_dim: int) -> dict:
    import torch

    from motvla.data.vqa import IGNORE, batch_layout
    from motvla.model.losses import linear_cross_entropy
    from motvla.train.de_sft import DomainExpertSFT

    torch.manual_seed(0)
    module = DomainExpertSFT(preset=preset, model_overrides={"state_dim": state_dim})
    module.configure_model()
    model = module.model.to(device)
    batch = _batch(preset, batch_size, state_dim)
    st = {"state": batch["state"], "has_state": batch["has_state"]}
    batch = {k: (v.to(device) if hasattr(v, "to") else v) for k, v in batch.items()}
    layout = batch_layout(batch)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    autocast = torch.autocast(device_type=device, dtype=torch.bfloat16)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def prefix():
        with torch.no_grad(), autocast:
            from motvla.model.backbone import KVCache

            model.generalist(
                model.embed(batch["input_ids"], batch["pixel_values"]), layout, KVCache(), need_output=False
            )

    def fast_nograd():
        with torch.no_grad(), autocast:
            model(batch["input_ids"], layout, batch["pixel_values"], **st)

    def step():
        with autocast:
            loss, _ = module._fast_loss(batch)  # the stage's own loss: the head only at target positions
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    def step_plain():
        module.hparams.chunked_loss = False  # lm_head on the target rows, then F.cross_entropy
        step()

    def joint_step():
        with autocast:
            hidden = model.joint_forward(batch["input_ids"], layout, batch["pixel_values"], **st)[0].hidden
            t = batch["query_targets"]
            valid = t != IGNORE
            loss = linear_cross_entropy(hidden[valid], model.lm_head.weight, t[valid])[0].mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    fn = {
        "prefix": prefix,
        "fast_nograd": fast_nograd,
        "step": step,
        "step_plain": step_plain,
        "joint_step": joint_step,
    }[mode]
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base_cuda = torch.cuda.memory_allocated()
    from motvla.inference.bench import time_fn

    times = time_fn(fn, 3, iters, sync)
    peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) / 1024  # MiB (ru_maxrss is KiB)
    if device == "cuda":
        peak = (torch.cuda.max_memory_allocated() - base_cuda) / 2**20
    return {
        "mode": mode,
        "p50_ms": statistics.median(times) * 1e3,
        "peak_mib": peak,
        "T": batch["input_ids"].shape[1],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--state-dim", type=int, default=25)
    ap.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.mode:
        print(json.dumps(run_mode(a.mode, a.preset, a.batch_size, a.iters, a.device, a.state_dim)))
        return
    res = {}
    for mode in ("prefix", "fast_nograd", "step", "step_plain", "joint_step"):
        out = subprocess.run(
            [sys.executable, __file__, "--mode", mode, "--preset", a.preset, "--batch-size", str(a.batch_size),
             "--iters", str(a.iters), "--device", a.device, "--state-dim", str(a.state_dim)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        res[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    T = res["step"]["T"]
    print(
        f"preset {a.preset} | batch {a.batch_size} x {T} prefix tokens | state token: "
        f"{'state_dim ' + str(a.state_dim) if a.state_dim else 'none'} | bf16 autocast | {a.device} | p50 of {a.iters}"
    )
    print(f"{'mode':<34}{'p50 ms':>10}{'peak MiB':>10}")
    labels = {
        "prefix": "no-grad generalist prefix (floor)",
        "fast_nograd": "no-grad fast-path forward",
        "step": "stage-1 step (fast path)",
        "step_plain": "same, head + F.cross_entropy",
        "joint_step": "step through the joint reference",
    }
    for m, r in res.items():
        print(f"{labels[m]:<34}{r['p50_ms']:>10.1f}{r['peak_mib']:>10.1f}")
    ratio = res["step"]["p50_ms"] / res["fast_nograd"]["p50_ms"]
    print(
        f"step / no-grad fast-path forward: {ratio:.2f}x (goal <= 1.5x: {'PASS' if ratio <= 1.5 else 'FAIL'})"
    )
    print(f"step / no-grad prefix alone: {res['step']['p50_ms'] / res['prefix']['p50_ms']:.2f}x")
    print(f"step / same step with the plain head: {res['step']['p50_ms'] / res['step_plain']['p50_ms']:.2f}x")
    print(
        f"step / joint-reference step (same chunked loss): time "
        f"{res['step']['p50_ms'] / res['joint_step']['p50_ms']:.2f}x, peak memory {res['step']['peak_mib']:.1f} "
        f"vs {res['joint_step']['peak_mib']:.1f} MiB"
    )


if __name__ == "__main__":
    main()
