"""Stage-2 policy cost per action step, and what the policy costs the rollout loop.

Prints, for a stage-2 checkpoint (default: the privileged variant's last checkpoint):

* fast reasoning (frozen backbone, one frame + task prompt -> h^DE), p50 / p90 ms;
* denoising one action chunk: DDPM 100 steps vs DDIM 10 steps, p50 / p90 ms;
* end-to-end policy Hz (per environment step, one chunk of ``n_action_steps`` per plan, reasoning every chunk);
* rollout env steps/s on ManiSkill with the policy beside the raw ManiSkill step rate (random actions,
  state observations, no rendering): how much the policy costs the loop.

    .venv/bin/python benchmarks/policy_latency.py [--checkpoint runs/ae_dp_privileged/checkpoints/last.ckpt]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", "--ckpt", default="runs/ae_dp_privileged/checkpoints/last.ckpt")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)

    from motvla.inference.policy import Policy
    from motvla.sim.env import make_env
    from motvla.sim.rollout import eval_seeds, observe, rollout

    policy = Policy.from_checkpoint(args.checkpoint)
    c = policy.expert.config
    env = make_env(
        policy.spec.env_id,
        obs_mode="state",
        control_mode=policy.spec.control_mode,
        image_size=policy.spec.image_size,
    )
    obs, _ = env.reset(seed=1_000_000)
    o = observe(env, obs, render=True)
    print(
        f"checkpoint {args.checkpoint}: action expert {sum(p.numel() for p in policy.expert.parameters()) / 1e6:.2f}M params "
        f"(width {c.width}, depth {c.depth}), H_I={c.obs_horizon}, H_A={c.action_horizon}, "
        f"n_action_steps={policy.spec.n_action_steps}, h^DE={policy.spec.hde}, images={c.use_images}, {args.threads} threads"
    )

    # fast reasoning, denoising per scheduler, one plan and the policy step: motvla bench's timers
    from motvla.inference.bench import bench_policy, summary, time_fn

    rows = {}
    if policy.spec.reasons:
        robot_state = np.asarray(o["state"], np.float32).reshape(1, -1)
        rows["fast reasoning"] = summary(time_fn(lambda: policy.reason(o["rgb"], robot_state), 3, args.iters))
    rows.update(bench_policy(policy, observation=o, schedulers=[("ddpm", 100), ("ddim", 10)], warmup=2,
                             iters=args.iters, device=torch.device("cpu")))  # fmt: skip
    print(f"{'':28s} {'p50 ms':>9s} {'p90 ms':>9s}")
    for k, r in rows.items():
        print(f"{k:28s} {r['p50_ms']:9.1f} {r['p90_ms']:9.1f}")
    reason = rows["fast reasoning"]["p50_ms"] if "fast reasoning" in rows else 0.0
    for k in ("denoise ddpm 100", "denoise ddim 10"):
        per_chunk = reason + rows[k]["p50_ms"]
        print(
            f"end-to-end ({k}): {per_chunk:.1f} ms per chunk of {policy.spec.n_action_steps} -> "
            f"{1000 * policy.spec.n_action_steps / per_chunk:.1f} actions/s (policy only); "
            f"{1000 / per_chunk:.1f} chunks/s"
        )
    print(f"policy step (Policy.act, mean over chunks, DDIM {policy.spec.num_inference_steps}): "
          f"{1e3 / rows['act']['mean_ms']:.1f} actions/s")  # fmt: skip

    # rollout loop vs raw env stepping
    t0, n = time.perf_counter(), 0
    for s in range(args.episodes):
        env.reset(seed=1_000_000 + s)
        for _ in range(100):
            env.step(env.action_space.sample())
            n += 1
    raw = n / (time.perf_counter() - t0)
    env.close()
    res = rollout(policy, policy.spec.env_id, eval_seeds(args.episodes), progress=False)
    print(
        f"rollout {policy.spec.env_id}: {res['env_steps_per_s']:.1f} env steps/s with the policy (DDIM "
        f"{policy.spec.num_inference_steps}, renders only to reason) vs raw ManiSkill {raw:.1f} steps/s "
        f"(state obs, random actions) = {res['env_steps_per_s'] / raw:.2f}x"
    )


if __name__ == "__main__":
    main()
