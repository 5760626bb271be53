"""Closed-loop evaluation in one process against several: episodes per second, the speed-up, and whether the
per-episode results are the same.

    python benchmarks/parallel_eval.py --checkpoint runs/ae_dp_privileged/checkpoints/last.ckpt [--episodes 20]
                                       [--workers 2] [--env PickCube-v1]

Runs the same unseen seeds twice, as `motvla evaluate` does: in this process (torch with the machine's cores) and
over ``--workers`` spawned processes (:mod:`motvla.sim.parallel`, the cores divided among them), and prints the wall
time of each (policy loading in the workers included: the pool is started inside the timing), their ratio, and
whether every episode's result (success, steps, clipped actions, errors) is the same. Episodes are seeded by their
seeds, so they agree up to float reductions that depend on the torch thread count.
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial


def main() -> None:
    import torch

    from motvla.inference.policy import Policy
    from motvla.sim.parallel import make_pool, parallel_rollout
    from motvla.sim.rollout import eval_seeds, rollout

    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", "--ckpt", default="runs/ae_dp_privileged/checkpoints/last.ckpt")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--env", default=None, help="task (default: the checkpoint's)")
    a = ap.parse_args()
    load = partial(Policy.from_checkpoint, a.checkpoint)
    policy = load()
    env_id = a.env or policy.spec.env_id
    seeds = eval_seeds(a.episodes)
    cores = os.cpu_count() or 1
    torch.set_num_threads(cores)
    t0 = time.perf_counter()
    one = rollout(policy, env_id, seeds)
    t_one = time.perf_counter() - t0
    t0 = time.perf_counter()
    pool = make_pool(a.workers)
    try:
        many = parallel_rollout(load, env_id, seeds, workers=a.workers, pool=pool)
    finally:
        pool.shutdown()
    t_many = time.perf_counter() - t0
    same = sum(x == y for x, y in zip(one["per_episode"], many["per_episode"], strict=True))
    print(f"\n{env_id}, {a.episodes} seeds, {cores} cores")
    print("| run | wall s | episodes/s | success_once |")
    print("|---|---|---|---|")
    print(
        f"| 1 process, {cores} threads | {t_one:.1f} | {a.episodes / t_one:.2f} | {one['success_once']:.2f} |"
    )
    print(f"| {a.workers} processes, {max(1, cores // a.workers)} threads each | {t_many:.1f} | "
          f"{a.episodes / t_many:.2f} | {many['success_once']:.2f} |")  # fmt: skip
    print(f"speed-up {t_one / t_many:.2f}x; per-episode results identical for {same}/{a.episodes} episodes")


if __name__ == "__main__":
    main()
