"""Is the two-cube scene (PickCubeChoice-v1) solvable from its state with the policy's control mode?

    python benchmarks/choice_scripted.py --episodes 30     # about 2 min alone on 2 CPU cores

A scripted state-feedback controller, no learning: in ``pd_ee_delta_pos`` (the policy's control mode) it moves
the gripper 5 cm above the named cube, down onto it, closes, and carries it to the goal, reading the cube and the
goal from the simulator. It plays the same unseen seeds on PickCube-v1 and on PickCubeChoice-v1 with each target
named. If it succeeds alike on both, the second cube neither blocks the grasp nor the carry for a controller
that goes where it should, and what a learned policy loses on the choice task is lost in the learning.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from motvla.sim.demos import EVAL_SEED_START
from motvla.sim.env import make_env
from motvla.sim.envs import CHOICE_ENV, CHOICE_TARGETS, register_choice_env

GAIN = 3.0
"""Action per metre of error, in units of the controller's 0.1 m full-scale delta: 3.3 cm off saturates."""
NEAR, AT = 0.01, 0.005
"""Metres: the pre-grasp point counts as reached within NEAR, the grasp point within AT."""
CLOSE_STEPS = 8
"""Steps the gripper is given to close before the carry starts."""


def play(env, seed: int, target: str | None, steps: int) -> dict:
    env.reset(seed=seed, **({"options": {"target": target}} if target else {}))
    u = env.unwrapped
    cube = u.cube  # the named cube on the choice task (motvla.sim.envs)
    others = [c for c in getattr(u, "cubes", {}).values() if c is not cube]
    start = [float(np.linalg.norm((o.pose.p[0] - cube.pose.p[0]).numpy()[:2])) for o in others]  # at reset
    phase, closing, once = "reach", 0, False
    for _ in range(steps):
        tcp, cp = u.agent.tcp.pose.p[0].numpy(), cube.pose.p[0].numpy()
        grip = 1.0
        if phase == "reach":
            goal = cp + np.array([0.0, 0.0, 0.05])
            if np.linalg.norm(goal - tcp) < NEAR:
                phase = "descend"
        if phase == "descend":
            goal = cp
            if np.linalg.norm(goal - tcp) < AT:
                phase = "close"
        if phase == "close":
            goal, grip, closing = cp, -1.0, closing + 1
            if closing > CLOSE_STEPS:
                phase = "carry"
        if phase == "carry":
            goal, grip = u.goal_site.pose.p[0].numpy(), -1.0
        delta = np.clip((goal - tcp) / 0.1 * GAIN, -1, 1)
        _, _, _, _, info = env.step(np.concatenate([delta, [grip]]).astype(np.float32))
        once |= bool(info["success"].item())
    return {"success": once, **({"other_dist": start[0]} if start else {})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=30, help="unseen seeds per task and target")
    ap.add_argument("--steps", type=int, default=150, help="episode length (the tasks' eval_steps)")
    a = ap.parse_args()
    register_choice_env()
    seeds = range(EVAL_SEED_START, EVAL_SEED_START + a.episodes)
    print(f"scripted controller, pd_ee_delta_pos, {a.episodes} unseen seeds each, {a.steps} steps")
    for env_id, targets in (("PickCube-v1", (None,)), (CHOICE_ENV, CHOICE_TARGETS)):
        env = make_env(env_id, obs_mode="state", control_mode="pd_ee_delta_pos", max_episode_steps=a.steps)
        for target in targets:
            t = time.perf_counter()
            res = [play(env, s, target, a.steps) for s in seeds]
            line = (
                f"{env_id:<18} target {target or '-':<4}  success {np.mean([r['success'] for r in res]):.2f}"
            )
            fails = sorted(r["other_dist"] for r in res if not r["success"] and "other_dist" in r)
            if target:
                near = min(r["other_dist"] for r in res)
                line += (
                    f"  closest other cube at reset {near:.3f} m; at failures {np.round(fails, 3).tolist()}"
                )
            print(line, f"({time.perf_counter() - t:.0f} s)", flush=True)
        env.close()


if __name__ == "__main__":
    main()
