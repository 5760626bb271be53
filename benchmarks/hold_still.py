"""Whether demos that end by holding still lift ``success_at_end``: the same stage file trained on the demos as
made and on the same seeds' demos with ``--hold_steps`` frames of holding still after the planner's last action,
same steps, both played on the same unseen seeds.

    python benchmarks/hold_still.py --hold_steps 30 --steps 4000 --episodes 100

The motion planner stops once the task is solved (PickCube-v1 counts it solved with the cube at the goal and the
arm still), so no demo shows what to do after that, while an evaluation episode runs on to its 150th step and
``success_at_end`` scores the last one. ``motvla data maniskill --hold_steps N`` records N frames of zero motion
with the gripper kept (:func:`motvla.sim.demos.hold_action`). The demos with them are written to
``<out>/data``, from the seeds of ``--data``'s demos (the same scenes and plans); the stage file
(``--stage``, default the privileged plain DP: no stage 1 or h^DE cache needed, so the data is the only
difference) is trained on each set. One ``motvla evaluate`` plays both checkpoints on the same seeds. It prints,
and writes to ``<out>/hold.md`` / ``hold.json``, success_once and success_at_end with their Wilson 95%
intervals and the exact McNemar test of each on the shared seeds. Every step is skipped when done
(``motvla.experiments.ablation.StepRunner``), so a rerun resumes.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motvla.core.files import write_json_atomic
from motvla.experiments.manipulation import read_results
from motvla.experiments.steps import StepRunner
from motvla.sim.intervals import mcnemar, wilson


@dataclass
class HoldRun(StepRunner):
    env_id: str = "PickCube-v1"
    hold_steps: int = 30
    steps: int = 4000
    episodes: int = 100
    workers: int = 2
    stage: str = "ae_dp_privileged_dp"
    seconds: dict[str, float] = field(default_factory=dict)
    command: str = "python benchmarks/hold_still.py"

    def demos(self) -> Path:
        """The held demos, from the same seeds as ``--data``'s (its manifests' counts, seed 0)."""
        src = Path(self.data) / "maniskill" / self.env_id / "episodes"
        counts = {}
        for split in ("train", "val"):
            m = src / split / "manifest.json"
            if not m.is_file():
                raise FileNotFoundError(
                    f"no {self.env_id} demos at {src / split}; run `motvla data default` first"
                )
            man = json.loads(m.read_text())
            if man.get("hold_steps") or man.get("scene"):
                raise ValueError(
                    f"{src / split} holds demos with hold_steps or distractors: give the plain ones"
                )
            counts[split] = man["seeds"][1] - man["seeds"][0]
        if json.loads((src / "train" / "manifest.json").read_text())["seed_start"] != 0:
            raise ValueError(f"{src / 'train'}'s demos do not start at seed 0; give the default's")
        argv = ["data", "maniskill", "--env", f"[{self.env_id}]", "--episodes", str(sum(counts.values())),
                "--val_episodes", str(counts["val"]), "--hold_steps", str(self.hold_steps),
                "--workers", str(self.workers), "--out", str(self.out / "data")]  # fmt: skip
        rec = self.step("data", f"hold{self.hold_steps}", argv)
        self.seconds["data"] = rec.get("seconds")
        return self.out / "data" / self.env_id

    def __call__(self) -> dict[str, Any]:
        if self.hold_steps < 1:
            raise ValueError(f"--hold_steps must be >= 1 (the variant to compare), got {self.hold_steps}")
        t0 = time.perf_counter()
        sources = {"as_made": Path(self.data) / "maniskill" / self.env_id, "hold": self.demos()}
        ckpts = {}
        for name, root in sources.items():
            cfg = self.stage_config(self.stage, name, "fit", self.steps)
            cfg["data"]["init_args"].update(
                train=str(root / "episodes/train"), val=str(root / "episodes/val")
            )
            path = self.write_config(cfg, name, "fit")
            rec = self.step(name, "fit", ["fit", "--config", str(path)], resumable=True)
            self.seconds[f"{name}/fit"] = rec.get("seconds")
            ckpts[name] = self.out / name / "fit" / "checkpoints" / "last.ckpt"
        ev = self.out / "eval" / "results"
        argv = ["evaluate", f"[{', '.join(str(c) for c in ckpts.values())}]", "--episodes", str(self.episodes),
                "--workers", str(self.workers), "--out", str(ev)]  # fmt: skip
        rec = self.step("eval", "unseen", argv)
        self.seconds["eval"] = rec.get("seconds")
        res: dict[str, Any] = {"env_id": self.env_id, "hold_steps": self.hold_steps, "steps": self.steps,
                               "episodes": self.episodes, "stage": self.stage, "seconds": self.seconds}  # fmt: skip
        if self.dry_run:
            return res
        # <out>/<name>/fit/checkpoints/last.ckpt: each result named by its run
        by_name = {Path(r["checkpoint"]).parents[2].name: r for r in read_results(ev)}
        rows = {}
        for name in ckpts:
            eps = by_name[name]["per_episode"]
            rows[name] = {
                k: {str(e["seed"]): bool(e[k]) for e in eps} for k in ("success_once", "success_at_end")
            }
        res["rows"] = rows
        res["wall_seconds_this_call"] = round(time.perf_counter() - t0, 1)
        return res


def markdown(res: dict[str, Any]) -> str:
    lines = [f"{res['env_id']}, `{res['stage']}`, {res['steps']} steps each, {res['episodes']} unseen seeds "
             f"(success [95% CI])", "", "| demos | success_once | success_at_end | fit s |", "|---|---|---|---|"]  # fmt: skip
    label = {"as_made": "as made", "hold": f"+ {res['hold_steps']} frames holding still"}

    def cell(per_seed: dict[str, bool]) -> str:
        k, n = sum(per_seed.values()), len(per_seed)
        lo, hi = wilson(k, n)
        return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}]"

    for name, row in res["rows"].items():
        fit = res["seconds"].get(f"{name}/fit")
        lines.append(f"| {label[name]} | {cell(row['success_once'])} | {cell(row['success_at_end'])} | "
                     f"{'-' if fit is None else round(fit)} |")  # fmt: skip
    lines.append("")
    a, b = res["rows"]["as_made"], res["rows"]["hold"]
    for k in ("success_once", "success_at_end"):
        only_hold = sum(b[k][s] and not a[k][s] for s in a[k])
        only_made = sum(a[k][s] and not b[k][s] for s in a[k])
        lines.append(f"{k}: held demos alone solved {only_hold} seeds, as made alone {only_made}; "
                     f"McNemar p = {mcnemar(only_hold, only_made):.3f}")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/hold_still")
    ap.add_argument("--data", default="data/default", help="the data root whose demos' seeds are made again")
    ap.add_argument("--env_id", default="PickCube-v1")
    ap.add_argument("--hold_steps", type=int, default=30)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--stage", default="ae_dp_privileged_dp", help="the stage file trained on both sets")
    ap.add_argument(
        "--dry_run", action="store_true", help="write the stage files, print the commands, run nothing"
    )
    a = ap.parse_args()
    run = HoldRun(out=Path(a.out), data=a.data, env_id=a.env_id, hold_steps=a.hold_steps, steps=a.steps,
                  episodes=a.episodes, workers=a.workers, stage=a.stage, dry_run=a.dry_run)  # fmt: skip
    res = run()
    if a.dry_run:
        return
    md = markdown(res)
    print(md)
    (run.out / "hold.md").write_text(md + "\n")
    write_json_atomic(run.out / "hold.json", res)


if __name__ == "__main__":
    main()
