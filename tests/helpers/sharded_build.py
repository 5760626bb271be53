"""For tests/test_distributed.py: builds a stage-1 backbone from weight directories into FSDP2 shards or DeepSpeed
ZeRO-3 partitions on each of 2 CPU processes (gloo) and compares every process's part with the same part of the
whole build.

``python sharded_build.py <fsdp2|zero3> <out.json> <{name: hp} as JSON>``: builds each model source in turn (one
launch for all of them: a process's start costs more than a tiny build) and rank 0 writes ``out.json`` with, per
name and process, what it holds (:func:`motvla.train.strategies.held_by_process`), the largest difference from the
whole build's part (and the parameter where it is) and whether the buffers equal the whole build's.
"""

import json
import os
import sys

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _compare(rank: int, kind: str, hp: dict, sharding, mesh) -> dict:
    """One model source built whole and into ``sharding``: this process's part against the whole build's."""
    from torch.distributed.tensor import distribute_tensor

    from motvla.inference.checkpoints import build_stage1_backbone, is_sharded_build
    from motvla.train.strategies import held_by_process

    whole = build_stage1_backbone(hp)
    sharded = build_stage1_backbone(hp, sharding=sharding)
    diffs = {}
    want = dict(whole.named_parameters())
    for name, p in sharded.named_parameters():
        full = want[name].detach()
        if kind == "fsdp2":
            mine = distribute_tensor(full, mesh, p.placements, src_data_rank=None).to_local()
            got = p.to_local().detach()
        else:  # ZeRO-3: the flattened tensor padded to 2 equal parts, part `rank`
            got = p.ds_tensor.detach().flatten()
            flat = torch.zeros(2 * got.numel())
            flat[: full.numel()] = full.flatten()
            mine = flat[rank * got.numel() : (rank + 1) * got.numel()]
        diffs[name] = float((got.float() - mine.float()).abs().max()) if got.numel() else 0.0
    buffers = {n: bool(torch.equal(b, dict(whole.named_buffers())[n])) for n, b in sharded.named_buffers()}
    return {
        "sharded": is_sharded_build(sharded),
        "held": held_by_process(sharded),
        "max_diff": max(diffs.values()),
        "worst": max(diffs, key=diffs.get),
        "buffers_equal": all(buffers.values()),
        "n_params": len(diffs),
    }


def _run(rank: int, kind: str, out: str, hps: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1")  # MASTER_PORT: a free port the parent chose (__main__)
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2")
    dist.init_process_group("gloo", rank=rank, world_size=2)
    from torch.distributed.device_mesh import init_device_mesh

    from motvla.train.strategies import FSDP2Build, Zero3Build

    mesh = None
    if kind == "fsdp2":
        mesh = init_device_mesh("cpu", (2,))
        sharding = FSDP2Build(mesh, "cpu")
    else:
        import deepspeed

        deepspeed.init_distributed(dist_backend="gloo")
        sharding = Zero3Build({"train_micro_batch_size_per_gpu": 1, "zero_optimization": {"stage": 3}})
    results = {}
    for source, hp in hps.items():
        results[source] = _compare(rank, kind, hp, sharding, mesh)
    reports = [None, None]
    dist.all_gather_object(reports, results)
    if rank == 0:
        with open(out, "w") as f:
            json.dump({source: [r[source] for r in reports] for source in hps}, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    import socket

    with socket.socket() as s:  # a free port, so that runs beside this one (pytest-xdist) do not collide
        s.bind(("127.0.0.1", 0))
        os.environ["MASTER_PORT"] = str(s.getsockname()[1])
    mp.spawn(_run, args=(sys.argv[1], sys.argv[2], json.loads(sys.argv[3])), nprocs=2)
