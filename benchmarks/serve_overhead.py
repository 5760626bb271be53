"""What serving costs: the same policy step through ``motvla serve`` (loopback websocket, msgpack) against the local
``Policy.act``, on the same machine and the same observations.

Prints, per setting, requests (policy steps) per second and p50 / p99 latency of a step, local vs served, and the
server's overhead as the ratio of the rates (local / served; alternating rounds of each); then the throughput of several clients at once (each its own episode; model calls are
serialised by the server). Two policy costs: the policy's own step (a chunk planned every n_action_steps, the rest
popped from the queue) and the protocol alone (a step that only pops: the wire's cost per request).

    .venv/bin/python benchmarks/serve_overhead.py [--checkpoint runs/ae_dp_privileged/checkpoints/last.ckpt]
        [--steps 400] [--clients 4]

Without ``--checkpoint``: an untrained action expert of the shipped size on PickCube's observation (64 px frames,
state), no reasoning backbone.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import torch


def _policy(ckpt: str | None):
    from motvla.inference.policy import Policy
    from motvla.model.action_expert import ActionExpert, ActionExpertConfig

    if ckpt:
        return Policy.from_checkpoint(ckpt)
    torch.manual_seed(0)
    cfg = ActionExpertConfig(action_dim=4, state_dim=25, image_size=64, use_images=True)
    stats = lambda d: {"min": [-1.0] * d, "max": [1.0] * d, "mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    return Policy.build(ActionExpert(cfg).eval(), scheduler={"num_train_timesteps": 100,
                  "beta_schedule": "squaredcos_cap_v2", "prediction_type": "epsilon", "clip_sample": True},
                  normalization={"state": stats(25), "actions": stats(4)}, state_keys=["state"], hde="none",
                  image_size=64, env_id="PickCube-v1", control_mode="pd_ee_delta_pos")  # fmt: skip


def _observations(policy, n: int) -> list[dict]:
    rng = np.random.default_rng(0)
    s = policy.spec.image_size or 64
    return [{**{k: rng.uniform(-0.1, 0.1, policy.state_norm[k].dim).astype(np.float32) for k in policy.spec.state_keys},
             "rgb": rng.integers(0, 255, (s, s, 3), np.uint8)} for _ in range(n)]  # fmt: skip


def _steps(p, obs: list[dict]) -> list[float]:
    out = []
    for o in obs:
        t = time.perf_counter()
        p.act(o)
        out.append(time.perf_counter() - t)
    return out


def _row(name: str, local: list[float], served: list[float]) -> None:
    def stats(ts):
        ms = np.asarray(ts) * 1e3
        return len(ts) / sum(ts), np.percentile(ms, 50), np.percentile(ms, 99)

    (lr, l50, l99), (sr, s50, s99) = stats(local), stats(served)
    print(f"{name:34s} {lr:9.1f} {sr:9.1f} {l50:9.2f} {s50:9.2f} {l99:9.2f} {s99:9.2f} {lr / sr:8.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", "--ckpt", default=None)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from motvla.serving import PolicyServer, RemotePolicy, ServerThread

    policy = _policy(args.checkpoint)
    obs = _observations(policy, args.steps)
    n = policy.spec.n_action_steps
    print(f"policy: {args.checkpoint or 'untrained action expert, shipped size'}; {args.steps} steps, a chunk every {n}; "
          f"{args.threads} torch threads; loopback websocket")  # fmt: skip
    print(f"{'':34s} {'local/s':>9s} {'served/s':>9s} {'p50 loc':>9s} {'p50 srv':>9s} {'p99 loc':>9s} "
          f"{'p99 srv':>9s} {'loc/srv':>9s}")  # fmt: skip
    with ServerThread(PolicyServer(policy, port=0)) as url:
        local = policy.fork()
        lt: list[float] = []
        st: list[float] = []
        with RemotePolicy(url) as remote:
            for p in (local, remote):  # warm-up
                p.reset(seed=0)
                _steps(p, obs[: 2 * n])
            # alternating rounds, so that a load change on the machine falls on both sides alike
            per = max(n, (len(obs) // args.rounds) // n * n)
            for r in range(args.rounds):
                part = obs[r * per : (r + 1) * per]
                for p, ts in ((local, lt), (remote, st)):
                    p.reset(seed=r)
                    ts.extend(_steps(p, part))
        _row("policy step (Policy.act)", lt, st)
        # the wire alone: steps that pop a queued action (every step but the chunk's first)
        _row("queued step only (the protocol)", [t for i, t in enumerate(lt) if i % n],
             [t for i, t in enumerate(st) if i % n])  # fmt: skip

        done: list[float] = []

        def client(k: int) -> None:
            with RemotePolicy(url) as c:
                c.reset(seed=k)
                done.extend(_steps(c, obs[: args.steps // args.clients]))

        t0 = time.perf_counter()
        threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        print(f"{args.clients} clients at once: {len(done) / wall:.1f} steps/s in all (one client: "
              f"{len(st) / sum(st):.1f}), p50 {np.percentile(done, 50) * 1e3:.2f} ms, p99 "
              f"{np.percentile(done, 99) * 1e3:.2f} ms per step")  # fmt: skip


if __name__ == "__main__":
    main()
