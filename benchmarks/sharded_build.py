"""Building a stage-1 backbone from a Qwen2 weight directory on 2 processes: whole on each (then sharded) against
straight into FSDP2 shards or ZeRO-3 partitions (files read tensor by tensor, each process its own rows). Per rank: peak resident memory, the
parameter bytes it holds afterwards, and the build's wall time.

    python benchmarks/sharded_build.py [--hidden 1024] [--layers 8] [--dir /tmp/qwen2-bench] [--json out.json]

A random Qwen2 (untied head, the Qwen2 vocabulary of 151,936) of the given width and depth is written once as
fp32 safetensors, then each mode runs in fresh processes (``torch.multiprocessing``, gloo, CPU), so each peak is
its own. ``whole`` is what every strategy did before: each process builds and loads the whole MoTVLA (generalist
+ mirrored expert) and FSDP2 shards it afterwards. ``fsdp2`` and ``zero3``
are :func:`motvla.model.loading.build` into the shards (:class:`motvla.train.strategies.FSDP2Build`, meta device then
``fully_shard``; :class:`motvla.train.strategies.Zero3Build`, ``deepspeed.zero.Init``). ``rss_MB`` (the peak) includes the Python process with torch and
transformers imported (``base_MB``, its resident memory before building, is that floor).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def _write(d: Path, hidden: int, layers: int) -> None:
    if (d / "model.safetensors").is_file():
        return
    import torch
    from transformers import Qwen2Config, Qwen2ForCausalLM

    from motvla.model.prompting import load_tokenizer

    heads = hidden // 64
    cfg = Qwen2Config(
        vocab_size=151936, hidden_size=hidden, intermediate_size=int(hidden * 2.75) // 8 * 8,
        num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=max(1, heads // 4),
        tie_word_embeddings=False, use_sliding_window=False,
    )  # fmt: skip
    torch.manual_seed(0)
    Qwen2ForCausalLM(cfg).save_pretrained(d)
    load_tokenizer().save_pretrained(d)


def _status_mb(field: str) -> float:
    """``VmHWM`` (this process's peak resident memory) or ``VmRSS`` from /proc (getrusage's ru_maxrss carries the
    launching process's peak across the spawn)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/self/status (this benchmark reads Linux's /proc)")


def _rank(rank: int, mode: str, d: str, port: str, out: str) -> None:
    import torch
    import torch.distributed as dist

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=port, RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2"
    )
    dist.init_process_group("gloo", rank=rank, world_size=2)
    from torch.distributed.device_mesh import init_device_mesh

    from motvla.inference.checkpoints import build_stage1_backbone
    from motvla.train.strategies import FSDP2Build, Zero3Build, held_by_process, shard_mot

    mesh = init_device_mesh("cpu", (2,))
    base = _status_mb("VmRSS")
    dist.barrier()
    t0 = time.perf_counter()
    hp = {"generalist_dir": d}
    if mode == "whole":
        model = shard_mot(build_stage1_backbone(hp), mesh)
    elif mode == "fsdp2":
        model = build_stage1_backbone(hp, sharding=FSDP2Build(mesh, torch.device("cpu")))
    else:
        import deepspeed

        deepspeed.init_distributed(dist_backend="gloo")
        config = {"train_micro_batch_size_per_gpu": 1, "zero_optimization": {"stage": 3}}
        model = build_stage1_backbone(hp, sharding=Zero3Build(config))
    seconds = time.perf_counter() - t0
    held = held_by_process(model)
    rep = {
        "rank": rank,
        "build_s": round(seconds, 2),
        "base_MB": round(base),
        "rss_MB": round(_status_mb("VmHWM")),
        "held_MB": round(held["local_param_bytes"] / 2**20),
        "params_M": round(held["total_params"] / 1e6, 1),
    }
    reps = [None, None]
    dist.all_gather_object(reps, rep)
    if rank == 0:
        Path(out).write_text(json.dumps(reps))
    dist.destroy_process_group()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hidden", type=int, default=1024)
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--dir", default="/tmp/motvla-bench-qwen2")
    ap.add_argument("--json")
    a = ap.parse_args()
    import torch.multiprocessing as mp

    d = Path(a.dir)
    print(f"[bench] writing a random Qwen2 (hidden {a.hidden}, {a.layers} layers) to {d} (once)", flush=True)
    _write(d, a.hidden, a.layers)
    results = {}
    os.environ.setdefault("DS_ACCELERATOR", "cpu")
    for i, mode in enumerate(("whole", "fsdp2", "zero3")):
        out = d / f"{mode}.json"
        mp.spawn(_rank, args=(mode, str(d), str(29610 + i), str(out)), nprocs=2)
        results[mode] = json.loads(out.read_text())
    print(f"MoTVLA of {results['whole'][0]['params_M']}M parameters (generalist + expert), 2 processes, fp32")
    print(f"{'mode':<8} {'rank':>4} {'build_s':>8} {'base_MB':>8} {'rss_MB':>8} {'held_MB':>8}")
    for mode, reps in results.items():
        for r in reps:
            print(
                f"{mode:<8} {r['rank']:>4} {r['build_s']:>8} {r['base_MB']:>8} {r['rss_MB']:>8} {r['held_MB']:>8}"
            )
    w = max(r["rss_MB"] - r["base_MB"] for r in results["whole"])
    for mode in ("fsdp2", "zero3"):
        s = max(r["rss_MB"] - r["base_MB"] for r in results[mode])
        print(f"peak above the floor, worst rank: {mode} {s} MB against whole {w} MB ({s / w:.2f}x)")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    sys.exit(main())
