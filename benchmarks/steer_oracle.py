"""Is the language-steered task (PickCubeChoice-v1) learnable from its demos when the policy is *told* the target?

    python benchmarks/steer_oracle.py                          # about 10 min fit + 5 min rollouts on 2 CPU cores
    python benchmarks/steer_oracle.py --variant target_first   # the same, with no choice left to learn

The steering measurement (docs/results.md, "Distractors and language steering") found MoTVLA and plain DP both near 0.02
success on the two-cube task, with h^DE separating the two prompts. That leaves two causes apart: the action
expert does not use the conditioning it is given, or the task is too hard for this many demos whatever the
conditioning. The oracle is the plain-DP stage file (no h^DE) told the target from the prompt, in training and in
rollouts, in one of three ways (``--variant``):

- ``onehot``: a one-hot of the target appended to the privileged state. It reaches the action chunk the way the
  cubes do, through the one state token per frame, so choosing by it must still be learned inside the state MLP:
  the selection is told, not done.
- ``target_first``: the privileged state reordered so that the named cube's slots come first. Nothing is left to
  choose: the policy reads its target where PickCube-v1's policy reads its one cube, the other cube a bystander.
  If this succeeds where ``onehot`` and MoTVLA fail, the choice itself is what is not learned.
- ``red_only``: the red episodes only, state unchanged, played with the red prompt: the second cube's presence
  alone, at half the demos.

Steps (each skipped when its output is complete, so a rerun resumes):
1. the demos (``--data``, both splits) rewritten as the variant shows them, and their statistics;
2. ``motvla fit`` of ``--config`` (default ``stages/ae_dp_privileged_dp.yaml``) on them, ``--steps`` steps, without
   the end-of-fit rollout callback (the simulator's privileged state is not shown as the variant shows it);
3. ``--episodes`` unseen seeds played once with each target named, the state shown as in training; it prints
   success and ``follows`` per target as ``motvla evaluate --steer true`` does, and writes ``results.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from motvla.data.formats import EPISODE_FORMAT
from motvla.data.shards import load_manifest, read_episodes, update_manifest, write_shards
from motvla.data.stats import compute_episode_stats
from motvla.experiments.steps import redirect_run
from motvla.sim.envs import CHOICE_ENV, CHOICE_TARGETS
from motvla.sim.tasks import task


def named_target(texts: list[str]) -> str:
    """The one target every text names (a prompt of the choice task names its cube's colour)."""
    found = {t for t in CHOICE_TARGETS for s in texts if f" {t} " in f" {s.lower()} "}
    if len(found) != 1:
        raise ValueError(
            f"expected the texts to name exactly one of {CHOICE_TARGETS}, they name {sorted(found)}: {texts}"
        )
    return found.pop()


def one_hot(target: str) -> np.ndarray:
    return np.eye(len(CHOICE_TARGETS), dtype=np.float32)[CHOICE_TARGETS.index(target)]


CUBE_SLOTS = task(CHOICE_ENV).target_slots
"""Where PickCubeChoice-v1's privileged state (width 55) keeps each cube (red 29:42, blue 42:55): its pose (7),
tcp-to-cube (3) and cube-to-goal (3), after qpos 9, qvel 9, is_grasped 1, tcp_pose 7 and goal_pos 3
(``TaskSpec.target_slots``; checked against the simulator by :func:`check_cube_slots`)."""
VARIANTS = ("onehot", "target_first", "red_only")
"""How the oracle is told the target: ``onehot`` appends a one-hot of it to the privileged state; ``target_first``
reorders the privileged state so that the named cube's slots come first (a blue episode's cubes swapped), so that
no choice is left to learn: the policy reads the target where PickCube-v1's policy reads its one cube;
``red_only`` trains and plays the red episodes only, the blue cube a bystander (nothing to choose, nothing told)."""


VARIANTS_TEXT = {
    "onehot": "target one-hot after the privileged state",
    "target_first": "privileged state reordered: the named cube's slots first",
    "red_only": "the red episodes only, the privileged state unchanged",
}


def tell(priv: np.ndarray, target: str, variant: str) -> np.ndarray:
    """Privileged state(s) (..., 55) as the oracle ``variant`` sees them for an episode whose target is ``target``."""
    if variant == "onehot":
        bit = np.broadcast_to(one_hot(target), (*priv.shape[:-1], len(CHOICE_TARGETS)))
        return np.concatenate([priv, bit], axis=-1)
    if variant == "target_first" and target == "blue":
        out = priv.copy()
        out[..., CUBE_SLOTS["red"]], out[..., CUBE_SLOTS["blue"]] = (
            priv[..., CUBE_SLOTS["blue"]],
            priv[..., CUBE_SLOTS["red"]],
        )
        return out
    return priv


def check_cube_slots() -> None:
    """:data:`CUBE_SLOTS` against the simulator: each slot's pose is that cube's pose at a reset."""
    from motvla.sim.env import make_env
    from motvla.sim.envs import register_choice_env

    register_choice_env()
    env = make_env(CHOICE_ENV, obs_mode="state")
    try:
        obs, _ = env.reset(seed=0)
        priv = obs[0].cpu().numpy()
        for name, sl in CUBE_SLOTS.items():
            pose = env.unwrapped.cubes[name].pose.raw_pose[0].cpu().numpy()
            if priv.shape != (55,) or not np.allclose(priv[sl][:7], pose, atol=1e-6):
                raise SystemExit(f"PickCubeChoice-v1's state layout changed: {name} is not at {sl}")
    finally:
        env.close()


def write_oracle_split(src: Path, dst: Path, variant: str = "onehot") -> dict[str, int]:
    """``src``'s episodes as the oracle ``variant`` sees them (:func:`tell`; ``red_only``: the red ones only), shards
    of 8, statistics included."""
    if (dst / "manifest.json").exists() and "stats" in load_manifest(dst):
        if load_manifest(dst).get("oracle_variant", "onehot") != variant:
            raise SystemExit(f"{dst} holds another oracle variant's demos; give another --out")
        return load_manifest(dst)["oracle_targets"]
    eps = []
    counts = dict.fromkeys(CHOICE_TARGETS, 0)
    for e in read_episodes(src, load_rgb=True):
        t = named_target(e.task_prompts)
        if variant == "red_only" and t != "red":
            continue
        counts[t] += 1
        e.privileged = tell(e.privileged, t, variant)
        e.validate()
        eps.append(e)
    write_shards(dst, eps.__getitem__, len(eps), fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=8,
                 desc=f"oracle {dst.name}")  # fmt: skip
    keep = {k: v for k, v in load_manifest(src).items() if k not in load_manifest(dst) and k != "stats"}
    update_manifest(
        dst,
        **keep,
        oracle=VARIANTS_TEXT[variant],
        oracle_variant=variant,
        oracle_order=list(CHOICE_TARGETS),
        oracle_targets=counts,
    )
    compute_episode_stats(dst)
    return counts


def stage_file(config: Path, out: Path, data: Path, steps: int) -> Path:
    # no end-of-fit rollouts: the simulator's privileged state is not shown as the variant shows it (step 3 does)
    cfg = redirect_run(yaml.safe_load(config.read_text()), out / "fit", "steer_oracle", "fit", steps)
    d = cfg["data"]["init_args"]
    if d.get("use_hde") or cfg["model"]["init_args"].get("hde", "none") != "none":
        raise SystemExit(f"{config} conditions on h^DE: the oracle is the plain-DP file (hde: none)")
    d["train"], d["val"] = str(data / "train"), str(data / "val")
    path = out / "steer_oracle.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


class OraclePolicy:
    """A policy trained on an oracle variant's demos: the target is taken from the episode's prompt and the
    simulator's privileged state is shown as the variant showed the demos' (:func:`tell`) before every step."""

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def __init__(self, policy, variant: str = "onehot") -> None:
        self.policy, self.variant = policy, variant
        self.target = None

    def reset(self, task_prompt=None, seed=None) -> None:
        self.target = named_target([task_prompt])
        self.policy.reset(task_prompt=task_prompt, seed=seed)

    def act(self, obs):
        return self.policy.act(
            {**obs, "privileged": tell(np.asarray(obs["privileged"]), self.target, self.variant)}
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--data", default="data/steer/PickCubeChoice-v1/episodes", help="the choice task's episodes"
    )
    ap.add_argument("--config", default="stages/ae_dp_privileged_dp.yaml")
    ap.add_argument("--out", default="runs/steer_oracle")
    ap.add_argument("--steps", type=int, default=4000, help="the budget of the steering measurement's runs")
    ap.add_argument("--episodes", type=int, default=50, help="unseen seeds, each played with every target")
    ap.add_argument(
        "--training_seeds",
        action="store_true",
        help="play the demos' own seeds instead, each with its demo's target (a correctness check)",
    )
    ap.add_argument("--variant", choices=VARIANTS, default="onehot", help="how the target is told (VARIANTS)")
    a = ap.parse_args()
    out = Path(a.out)
    data = out / "data"
    t0 = time.perf_counter()
    if a.variant == "target_first":
        check_cube_slots()
    for split in ("train", "val"):
        counts = write_oracle_split(Path(a.data) / split, data / split, a.variant)
        print(split, "demos per target:", counts, flush=True)
    ckpt = out / "fit" / "checkpoints" / "last.ckpt"
    done = out / "fit.done"
    if not done.exists():
        cfg = stage_file(Path(a.config), out, data, a.steps)
        cmd = [sys.executable, "-m", "motvla.cli", "fit", "--config", str(cfg)]
        if ckpt.exists():
            cmd += ["--ckpt_path", str(ckpt)]
        t = time.perf_counter()
        subprocess.run(cmd, check=True)
        done.write_text(json.dumps({"seconds": round(time.perf_counter() - t, 1), "steps": a.steps}))
    from motvla.inference.policy import Policy
    from motvla.sim.rollout import EVAL_SEED_START, format_results, rollout, summarize

    policy = OraclePolicy(Policy.from_checkpoint(ckpt), a.variant)
    seeds = range(a.episodes) if a.training_seeds else range(EVAL_SEED_START, EVAL_SEED_START + a.episodes)
    per_episode, seconds = [], 0.0
    targets = ("red",) if a.variant == "red_only" else CHOICE_TARGETS
    for target in (None,) if a.training_seeds else targets:
        r = rollout(policy, CHOICE_ENV, seeds, target=target)
        per_episode += r["per_episode"]
        seconds += r["seconds"]
    res = summarize(CHOICE_ENV, per_episode, seconds, [])
    res["fit"] = json.loads(done.read_text())
    (out / ("results_training_seeds.json" if a.training_seeds else "results.json")).write_text(
        json.dumps(res, indent=1)
    )
    print(format_results([res]))
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
