"""Run by tests/test_distributed.py: 2 gloo processes where rank 1 enters a guarded gather that rank 0 never
joins (rank 0 sleeps). Rank 1 must end itself with the deadline's message (exit 3) instead of waiting."""

import os
import sys
import time

import torch.distributed as dist
import torch.multiprocessing as mp


def run(rank: int, port: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=port, MOTVLA_COLLECTIVE_TIMEOUT="3")
    dist.init_process_group("gloo", rank=rank, world_size=2)
    from motvla.train.distributed import deadline

    if rank == 0:
        time.sleep(60)  # stands for a rank stuck elsewhere (another collective, a long step)
        return
    parts = [None, None]
    with deadline("a test gather"):
        dist.all_gather_object(parts, [rank])


if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    ps = [ctx.Process(target=run, args=(r, sys.argv[1])) for r in range(2)]
    for p in ps:
        p.start()
    ps[1].join(timeout=50)
    code = ps[1].exitcode
    ps[0].kill()
    print(f"rank1 exit {code}")
