"""Reasoning latency, the paper's protocol (appendix "Reasoning Latency").

Same image and prompt every iteration, warm-up first, then ``--iters`` timed iterations (default 50);
bf16 where supported; GPU timings are synchronised. Reports p50 / p90 latency and Hz of

  (a) generalist prefill alone (prompt + image tokens -> next-token logits),
  (b) fast reasoning (one forward: prefill K/V + domain expert over the queries),
  (c) slow reasoning of ``--max-new-tokens`` tokens (prefill + autoregressive decode with a KV cache),

and the ratios fast/prefill (goal <= 1.3x) and Hz fast/slow (goal >= 3x). All three go through the
public API (``fast_reason``, ``slow_reason``) or the same code path (prefill), tokenisation and image
preprocessing included, so they are compared like for like.

    python benchmarks/reasoning_latency.py                       # CPU default workload (preset small)
    python benchmarks/reasoning_latency.py --device cuda --preset 0.5b
    python benchmarks/reasoning_latency.py --device cuda --preset 7b
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from motvla import MoTVLA
from motvla.inference.bench import bench_backbone, prompt_with_tokens


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", choices=("bf16", "fp32"), default="bf16")
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--prompt-tokens", type=int, default=32)
    ap.add_argument("--max-new-tokens", type=int, default=16)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda but no CUDA device is visible")
    torch.manual_seed(0)
    model = MoTVLA.from_preset(args.preset).eval()
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    # Weights cast to bf16 (not autocast): on CPU autocast over fp32 weights slows autoregressive decoding.
    model.to(device=dev, dtype=dtype)
    size = model.config.vision.image_size
    image = np.random.default_rng(0).integers(0, 255, (size, size, 3), dtype=np.uint8)
    prompt = prompt_with_tokens(model, args.prompt_tokens)
    ids, _, _ = model.encode(prompt, image)
    n_img = model.config.vision.num_image_tokens
    n_gen = sum(
        p.numel() for n, p in model.named_parameters() if n in set(model.parameter_groups()["generalist"])
    )
    # the same timers and code paths as `motvla bench` (motvla.inference.bench)
    results = bench_backbone(model, image=image, prompt=prompt, max_new_tokens=args.max_new_tokens,
                             warmup=args.warmup, iters=args.iters, device=dev)  # fmt: skip
    dev_name = (
        torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU x{torch.get_num_threads()} threads"
    )
    print(
        f"device: {dev_name} | preset {args.preset} | {args.dtype} | generalist {n_gen / 1e6:.1f}M params | "
        f"prefix {ids.shape[1]} tokens ({n_img} image + {ids.shape[1] - n_img} text) | "
        f"{model.config.num_queries} queries | slow {args.max_new_tokens} tokens | {args.iters} iters after "
        f"{args.warmup} warm-up"
    )
    print(f"{'path':<28}{'p50 ms':>10}{'p90 ms':>10}{'Hz (p50)':>10}")
    labels = {
        "prefill": "(a) generalist prefill",
        "fast": "(b) fast reasoning",
        "slow": f"(c) slow reasoning {args.max_new_tokens} tok",
    }
    p50 = {k: r["p50_ms"] for k, r in results.items()}
    for name, r in results.items():
        print(f"{labels[name]:<28}{r['p50_ms']:>10.2f}{r['p90_ms']:>10.2f}{r['hz']:>10.1f}")
    r1 = p50["fast"] / p50["prefill"]
    r2 = p50["slow"] / p50["fast"]
    print(f"fast / prefill latency: {r1:.2f}x  (goal <= 1.3x: {'PASS' if r1 <= 1.3 else 'FAIL'})")
    print(f"fast Hz / slow Hz:      {r2:.2f}x  (goal >= 3x: {'PASS' if r2 >= 3 else 'FAIL'})")


if __name__ == "__main__":
    main()
