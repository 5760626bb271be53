"""One stage-1 training step's time and peak memory beside ``motvla plan``'s prediction for the same setting
(#35: the planner's figures, measured). Run by ``scripts/gpu_check.sh``; prints one JSON line.

    python benchmarks/plan_check.py --preset 0.5b --device cuda --precision bf16-mixed --batch 4 --steps 5
    python benchmarks/plan_check.py --preset debug --device cpu --precision 32-true --steps 2   # the smoke size

The batch is ``--batch`` procedural VQA samples at the preset's image size, padded to ``--seq`` tokens (the length
the planner counts activations for). Single process (the plan's ``ddp`` column on 1 GPU: the whole model, AdamW on
the trainable set). Peak memory: ``torch.cuda.max_memory_allocated`` after the timed steps (GPU only; on CPU the
figure is left out)."""

from __future__ import annotations

import argparse
import json
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="32-true", help="32-true, bf16-mixed or bf16-true")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--seq", type=int, default=512)
    ap.add_argument("--steps", type=int, default=5, help="timed steps (one untimed step first)")
    a = ap.parse_args()

    from motvla.data.pipeline import to_torch
    from motvla.data.procedural import procedural_sample
    from motvla.data.vqa import VQAEncoder, batch_layout, collate_vqa
    from motvla.model.prompting import load_tokenizer
    from motvla.train.de_sft import DomainExpertSFT
    from motvla.train.plan import count_stage1, per_gpu

    args = {"preset": a.preset, "model_overrides": {"state_dim": 0}}
    module = DomainExpertSFT(**args, lr=1e-4, warmup_steps=1, total_steps=a.steps + 1)
    module.configure_model()
    dev = torch.device(a.device)
    model = module.model.to(dev)
    if a.precision == "bf16-true":
        model = model.to(torch.bfloat16)
    c = model.config
    size = c.vision.image_size if c.vision is not None else 32
    enc = VQAEncoder(load_tokenizer(), image_size=size, num_image_tokens=c.vision.num_image_tokens if c.vision else 0,
                     num_queries=c.num_queries, max_tokens=a.seq, state_dim=0)  # fmt: skip
    samples = [enc(procedural_sample(i, split="train", image_size=size).to_wds()) for i in range(a.batch)]
    for s in samples:
        s["mode"] = "fast"  # the domain expert's step (the queries' loss), as stage 1 trains on robot data
    b = to_torch(collate_vqa(samples, enc.prompts.pad_id, [a.seq]))
    b = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in b.items()}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=a.precision == "bf16-mixed")

    def step() -> float:
        with autocast:
            out = model(b["input_ids"], batch_layout(b), b["pixel_values"])
            loss = out.hidden.float().pow(2).mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        return float(loss)

    step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(a.steps):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    ms = (time.perf_counter() - t0) / a.steps * 1e3
    planned = per_gpu(count_stage1(args), "ddp", 1, a.precision, batch=a.batch, seq=a.seq)
    record = {
        "preset": a.preset, "device": str(dev), "precision": a.precision, "batch": a.batch, "seq": a.seq,
        "step_ms": round(ms, 1),
        "peak_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2) if dev.type == "cuda" else None,
        "planned_gib": round(planned.total / 2**30, 2),
    }  # fmt: skip
    print(json.dumps(record))


if __name__ == "__main__":
    main()
