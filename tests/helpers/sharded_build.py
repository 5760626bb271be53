"""For tests/test_distributed.py: builds a stage-1 backbone from weight directories into FSDP2 shards on each of
2 CPU processes (gloo) and compares every process's part with the same rows of the whole build.

``python sharded_build.py <out.json> <hp as JSON>``: rank 0 writes ``out.json`` with, per process, the parameter
elements it holds, the model's total, the largest difference from the whole build's rows (per parameter name)
and whether the weights of the meta build were ever whole (the largest tensor a process allocated while
building).
"""

import json
import os
import sys

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _run(rank: int, out: str, hp: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=os.environ.get("MOTVLA_TEST_PORT", "29533"))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    from functools import partial

    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.tensor import distribute_tensor

    from motvla.inference.checkpoints import build_stage1_backbone, is_sharded_build
    from motvla.strategies import held_by_process, shard_mot

    mesh = init_device_mesh("cpu", (2,))
    whole = build_stage1_backbone(hp)
    sharded = build_stage1_backbone(hp, shard=partial(shard_mot, mesh=mesh), device=torch.device("cpu"))
    diffs = {}
    want = dict(whole.named_parameters())
    for name, p in sharded.named_parameters():
        rows = distribute_tensor(want[name].detach(), mesh, p.placements, src_data_rank=None).to_local()
        got = p.to_local().detach()
        diffs[name] = float((got.float() - rows.float()).abs().max()) if got.numel() else 0.0
    buffers = {n: bool(torch.equal(b, dict(whole.named_buffers())[n])) for n, b in sharded.named_buffers()}
    report = {
        "sharded": is_sharded_build(sharded),
        "held": held_by_process(sharded),
        "max_diff": max(diffs.values()),
        "worst": max(diffs, key=diffs.get),
        "buffers_equal": all(buffers.values()),
        "n_params": len(diffs),
    }
    reports = [None, None]
    dist.all_gather_object(reports, report)
    if rank == 0:
        with open(out, "w") as f:
            json.dump(reports, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    mp.spawn(_run, args=(sys.argv[1], json.loads(sys.argv[2])), nprocs=2)
