"""Stage-2 policy cost per action step, and what the policy costs the rollout loop.

Prints, for a stage-2 checkpoint (default: the privileged variant's last checkpoint):

* fast reasoning (frozen backbone, one frame + task prompt -> h^DE), p50 / p90 ms;
* denoising one action chunk: DDPM 100 steps vs DDIM 10 steps, p50 / p90 ms;
* end-to-end policy Hz (per environment step, one chunk of ``n_action_steps`` per plan, reasoning every chunk);
* rollout env steps/s on ManiSkill with the policy beside the raw ManiSkill step rate (random actions,
  state observations, no rendering): how much the policy costs the loop.

    .venv/bin/python benchmarks/policy_latency.py [--ckpt runs/ae_dp_privileged/checkpoints/last.ckpt]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def pct(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs) * 1000
    return float(np.percentile(a, 50)), float(np.percentile(a, 90))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", default="runs/ae_dp_privileged/checkpoints/last.ckpt")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)

    from motvla.model.diffusion import denoise, sample_scheduler
    from motvla.policy import Policy
    from motvla.sim.env import make_env
    from motvla.sim.rollout import eval_seeds, observe, rollout

    policy = Policy.from_checkpoint(args.ckpt)
    c = policy.expert.config
    env = make_env(
        policy.env_id, obs_mode="state", control_mode=policy.control_mode, image_size=policy.image_size
    )
    obs, _ = env.reset(seed=1_000_000)
    o = observe(env, obs, render=True)
    print(
        f"checkpoint {args.ckpt}: action expert {sum(p.numel() for p in policy.expert.parameters()) / 1e6:.2f}M params "
        f"(width {c.width}, depth {c.depth}), H_I={c.obs_horizon}, H_A={c.action_horizon}, "
        f"n_action_steps={policy.n_action_steps}, h^DE={policy.hde}, images={c.use_images}, {args.threads} threads"
    )

    # fast reasoning
    times = []
    robot_state = np.asarray(o["state"], np.float32).reshape(1, -1)
    for i in range(args.iters + 3 if policy.hde != "none" else 0):
        t0 = time.perf_counter()
        policy.reason(o["rgb"], robot_state)
        if i >= 3:
            times.append(time.perf_counter() - t0)
    reason = pct(times) if times else (0.0, 0.0)

    # denoising: condition once, then the sampler's loop
    policy.reset()
    policy.act(o)  # fills the windows and the h^DE cache
    state = torch.from_numpy(np.stack(policy.states))[None]
    frames = torch.from_numpy(np.stack(policy.frames))[None] if c.use_images else None
    hde, mask = policy.hde_cache if policy.hde_cache else (None, None)
    rows = {}
    for name, sampler, steps in (("DDPM 100", "ddpm", 100), ("DDIM 10", "ddim", 10)):
        sched = sample_scheduler(policy.scheduler_config, sampler, steps)
        ts = []
        n = max(5, args.iters // (5 if steps == 100 else 1))
        for i in range(n + 2):
            t0 = time.perf_counter()
            cond, cm = policy.expert.encode_condition(state, frames, hde, mask)
            denoise(policy.expert, sched, cond, cm)
            if i >= 2:
                ts.append(time.perf_counter() - t0)
        rows[name] = pct(ts)
    print(f"{'':28s} {'p50 ms':>9s} {'p90 ms':>9s}")
    print(f"{'fast reasoning':28s} {reason[0]:9.1f} {reason[1]:9.1f}")
    for k, (a, b) in rows.items():
        print(f"{'denoise ' + k:28s} {a:9.1f} {b:9.1f}")
    for k in rows:
        per_chunk = reason[0] + rows[k][0]
        print(
            f"end-to-end ({k}): {per_chunk:.1f} ms per chunk of {policy.n_action_steps} -> "
            f"{1000 * policy.n_action_steps / per_chunk:.1f} actions/s (policy only); "
            f"{1000 / per_chunk:.1f} chunks/s"
        )

    # rollout loop vs raw env stepping
    t0, n = time.perf_counter(), 0
    for s in range(args.episodes):
        env.reset(seed=1_000_000 + s)
        for _ in range(100):
            env.step(env.action_space.sample())
            n += 1
    raw = n / (time.perf_counter() - t0)
    env.close()
    res = rollout(policy, policy.env_id, eval_seeds(args.episodes), progress=False)
    print(
        f"rollout {policy.env_id}: {res['env_steps_per_s']:.1f} env steps/s with the policy (DDIM "
        f"{policy.num_inference_steps}, renders only to reason) vs raw ManiSkill {raw:.1f} steps/s "
        f"(state obs, random actions) = {res['env_steps_per_s'] / raw:.2f}x"
    )


if __name__ == "__main__":
    main()
