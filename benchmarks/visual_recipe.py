"""What each part of the visual policy's recipe buys: the shipped ``stages/ae_dp.yaml`` beside itself with one part
taken away, same demos, same stage 1 and h^DE cache, same steps, the same seeds.

    python benchmarks/visual_recipe.py --backbone runs/de_sft/checkpoints/last.ckpt --steps 1000 --episodes 30

The shipped visual recipe (docs/stages.md, "Stage 2" and docs/visual_policy.md) is diffusion-policy practice on top of the paper's visual setting
(5 frames + robot state + ManiSkill's image-mode extra + h^DE): the spatial-softmax keypoint encoder, +-3 px
random shifts of each training window, and a training-time auxiliary loss predicting the object poses from each
frame's visual tokens. The variants (``--variants``):

- ``recipe``: ``stages/ae_dp.yaml`` as shipped;
- ``no_aux``: without the auxiliary object-pose loss (``aux_weight: 0``);
- ``no_shift``: without the random shifts (``random_shift: 0``);
- ``grid``: the ``grid`` encoder (average-pooled ``image_grid^2`` tokens per frame) instead of keypoints;
- ``plain``: none of the three (grid, no shifts, no aux loss): the recipe before them, the goal still given.

Each variant is one ``motvla fit`` of ``--steps`` steps with the end-of-fit rollout callbacks left out (the
evaluation is its own step), then ``motvla evaluate`` on ``--episodes`` unseen seeds and on the demos' own first
``--episodes`` seeds (``--training_seeds true``: the correctness check: a policy that cannot replay its own demos'
scenes has a bug or too few updates). Every step is skipped when done (``motvla.experiments.ablation.StepRunner``), so a rerun
resumes. It prints, and writes to ``<out>/recipe.md`` / ``recipe.json``, success_once with its Wilson 95% interval
on both seed sets, success_at_end, and each step's CPU time.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motvla.core.files import write_json_atomic
from motvla.experiments.manipulation import read_results, result_cell
from motvla.experiments.steps import StepRunner, set_dotted
from motvla.sim.intervals import mcnemar

VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "recipe": ("as shipped: keypoints, +-3 px shifts, aux object-pose loss", {}),
    "no_aux": ("without the aux loss", {"model.init_args.aux_weight": 0.0, "data.init_args.aux_keys": []}),
    "no_shift": ("without the shifts", {"model.init_args.random_shift": 0}),
    "grid": ("grid encoder instead of keypoints", {"model.init_args.expert.image_encoder": "grid"}),
    "plain": (
        "grid, no shifts, no aux (the goal still given)",
        {
            "model.init_args.expert.image_encoder": "grid",
            "model.init_args.random_shift": 0,
            "model.init_args.aux_weight": 0.0,
            "data.init_args.aux_keys": [],
        },
    ),
}


@dataclass
class RecipeRun(StepRunner):
    env_id: str = "PickCube-v1"
    backbone: str | None = None
    steps: int = 1000
    episodes: int = 30
    train_episodes: int | None = None
    curve: tuple[int, ...] = ()
    workers: int = 2
    variants: tuple[str, ...] = tuple(VARIANTS)
    seconds: dict[str, float] = field(default_factory=dict)
    command: str = "python benchmarks/visual_recipe.py"

    def stage1(self) -> str:
        if self.backbone:
            if not Path(self.backbone).exists():
                raise FileNotFoundError(
                    f"no stage-1 checkpoint at {self.backbone}; drop --backbone to train one"
                )
            return self.backbone
        ckpt, _, _ = self.fit("de_sft", "stage1", "fit", None, lambda cfg: None)
        return str(ckpt)

    def caches(self, backbone: str) -> dict[str, str]:
        feats = {}
        for split in ("train", "val"):
            out = self.out / "features" / split
            argv = ["data", "cache-features", "--checkpoint", backbone, "--shards",
                    f"{self.data}/maniskill/{self.env_id}/episodes/{split}", "--out", str(out)]  # fmt: skip
            self.step("features", f"{split}-cached", argv)
            feats[split] = str(out)
        return feats

    def variant(self, name: str, feats: dict[str, str]) -> dict[str, Any]:
        cfg = self.stage_config("ae_dp", name, "fit", self.steps)
        cfg["trainer"]["callbacks"] = [
            c for c in cfg["trainer"]["callbacks"] if not c["class_path"].endswith("RolloutEvaluation")
        ]
        cfg["model"]["init_args"]["backbone_ckpt"] = None  # the cache records its backbone
        cfg["data"]["init_args"].update(train=feats["train"], val=feats["val"])
        for k, v in VARIANTS[name][1].items():
            set_dotted(cfg, k, v)
        every = next((c["init_args"].get("every_n_train_steps") for c in cfg["trainer"]["callbacks"]
                      if c["class_path"].endswith("ModelCheckpoint")), None)  # fmt: skip
        off = [s for s in self.curve if s < self.steps and (not every or s % every)]
        if off:  # named before an hour of training, not when the evaluation finds no checkpoint
            raise ValueError(f"--curve steps {off} are not saved: the stage file saves every {every} steps")
        path = self.write_config(cfg, name, "fit")
        rec = self.step(name, "fit", ["fit", "--config", str(path)], resumable=True)
        self.seconds[f"{name}/fit"] = rec.get("seconds")
        ckpt = self.out / name / "fit" / "checkpoints" / "last.ckpt"
        # the learning curve: the saved steps (ModelCheckpoint's step{step:06d}.ckpt) played on the training seeds
        # in the same evaluation as last.ckpt, on the same seeds
        earlier = [s for s in sorted(set(self.curve)) if 0 < s < self.steps]
        curve_ckpts = [str(ckpt.parent / f"step{s:06d}.ckpt") for s in earlier]
        cells: dict[str, Any] = {}
        for seeds, extra, n, more in (
            ("unseen", [], self.episodes, []),
            ("train", ["--training_seeds", "true"], self.train_episodes or self.episodes, curve_ckpts),
        ):
            ev = self.out / name / f"eval-{seeds}"
            target = f"[{', '.join([*more, str(ckpt)])}]" if more else str(ckpt)
            argv = ["evaluate", target, "--episodes", str(n), "--workers", str(self.workers),
                    "--out", str(ev), *extra]  # fmt: skip
            rec = self.step(name, f"eval-{seeds}", argv)
            self.seconds[f"{name}/eval-{seeds}"] = rec.get("seconds")
            if self.dry_run:
                continue
            by_ckpt = {Path(r.get("checkpoint") or ckpt).name: r for r in read_results(ev)}
            r = by_ckpt[ckpt.name]
            per_seed = {str(e["seed"]): bool(e["success_once"]) for e in r["per_episode"]}
            cells[seeds] = {**result_cell(r), "per_seed": per_seed}
            if more:
                points = [(s, by_ckpt[Path(c).name]) for s, c in zip(earlier, more, strict=True)]
                cells[f"{seeds}_curve"] = [
                    {"step": s, **result_cell(x)} for s, x in [*points, (self.steps, r)]
                ]
        return cells

    def __call__(self) -> dict[str, Any]:
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
        t0 = time.perf_counter()
        feats = self.caches(self.stage1())
        rows = {v: self.variant(v, feats) for v in self.variants}
        return {"env_id": self.env_id, "steps": self.steps, "episodes": self.episodes,
                "train_episodes": self.train_episodes or self.episodes, "rows": rows,
                "seconds": self.seconds, "wall_seconds_this_call": round(time.perf_counter() - t0, 1)}  # fmt: skip


def paired(res: dict[str, Any], base: str = "recipe") -> list[str]:
    """Each variant against ``base`` on the same seeds, both seed sets pooled: the seeds only one of them solved,
    and the exact McNemar p-value (the intervals of the table ignore that the seeds are shared)."""
    lines = []
    ref = res["rows"].get(base)
    for v, cells in res["rows"].items():
        if v == base or not ref:
            continue
        a = b = 0
        for seeds in ("unseen", "train"):
            x, y = ref[seeds]["per_seed"], cells[seeds]["per_seed"]
            a += sum(x[k] and not y[k] for k in x)
            b += sum(y[k] and not x[k] for k in x)
        lines.append(
            f"{v} vs {base}: {base} alone solved {a} seeds, {v} alone {b}; McNemar p = {mcnemar(a, b):.3f}"
        )
    return lines


def markdown(res: dict[str, Any]) -> str:
    n_train = res.get("train_episodes", res["episodes"])
    seeds = f"{res['episodes']} seeds per set" if n_train == res["episodes"] else (
        f"{res['episodes']} unseen seeds, {n_train} training seeds")  # fmt: skip
    lines = [f"{res['env_id']}, {res['steps']} steps each, {seeds} (success_once [95% CI]; success_at_end)", "",
             "| variant | what differs | unseen seeds | training seeds | fit s |", "|---|---|---|---|---|"]  # fmt: skip

    def cell(c: dict[str, Any] | None) -> str:
        if not c:
            return "-"
        return f"{c['success_once']:.2f} [{c['ci'][0]:.2f}, {c['ci'][1]:.2f}]; {c['success_at_end']:.2f}"

    for v, cells in res["rows"].items():
        fit = res["seconds"].get(f"{v}/fit")
        lines.append(f"| {v} | {VARIANTS[v][0]} | {cell(cells.get('unseen'))} | {cell(cells.get('train'))} | "
                     f"{'-' if fit is None else round(fit)} |")  # fmt: skip
    curves = []
    for v, cells in res["rows"].items():
        for key in ("train_curve", "unseen_curve"):
            if cells.get(key):
                pts = ", ".join(f"{p['step']}: {cell(p)}" for p in cells[key])
                curves.append(f"{v} on the {key.split('_')[0]} seeds by step: {pts}")
    pairs = paired(res)
    return "\n".join([*lines, *(["", *pairs] if pairs else []), *(["", *curves] if curves else [])])


def curve_figure(res: dict[str, Any], path: Path) -> bool:
    """success_once (with its Wilson interval) and success_at_end against the training step, one line per variant
    and seed set that has a curve (``--curve``), with the unseen figure at the last step; False when none has."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    drawn = False
    for i, (v, cells) in enumerate(res["rows"].items()):
        pts = cells.get("train_curve")
        if not pts:
            continue
        drawn = True
        x = [p["step"] for p in pts]
        y = [p["success_once"] for p in pts]
        err = [[p["success_once"] - p["ci"][0] for p in pts], [p["ci"][1] - p["success_once"] for p in pts]]
        ax.errorbar(x, y, yerr=err, color=f"C{i}", marker="o", capsize=3, label=f"{v}: training seeds")
        ax.plot(x, [p["success_at_end"] for p in pts], color=f"C{i}", ls=":", label=f"{v}: same, at end")
        if cells.get("unseen"):
            u = cells["unseen"]
            ax.errorbar([res["steps"]], [u["success_once"]], color=f"C{i}", marker="s", capsize=3,
                        yerr=[[u["success_once"] - u["ci"][0]], [u["ci"][1] - u["success_once"]]],
                        ls="none", mfc="white", label=f"{v}: unseen seeds")  # fmt: skip
    if drawn:
        ax.set_xlabel("training step")
        ax.set_ylabel("success_once (95% CI)")
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{res['env_id']}, visual policy", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    plt.close(fig)
    return drawn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/visual_recipe")
    ap.add_argument("--data", default="data/default")
    ap.add_argument("--env_id", default="PickCube-v1")
    ap.add_argument("--backbone", help="a stage-1 checkpoint (default: train stages/de_sft.yaml on --data)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument(
        "--train_episodes", type=int, help="training seeds played (default --episodes; <= the demos)"
    )
    ap.add_argument(
        "--curve", type=int, nargs="*", default=[],
        help="also play these saved steps (multiples of 500) on the training seeds: a learning curve",
    )  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument(
        "--dry_run", action="store_true", help="write the stage files, print the commands, run nothing"
    )
    a = ap.parse_args()
    run = RecipeRun(out=Path(a.out), data=a.data, env_id=a.env_id, backbone=a.backbone, steps=a.steps,
                    episodes=a.episodes, train_episodes=a.train_episodes,
                    curve=tuple(a.curve), workers=a.workers, variants=tuple(a.variants), dry_run=a.dry_run)  # fmt: skip
    res = run()
    if a.dry_run:
        return
    md = markdown(res)
    print(md)
    (run.out / "recipe.md").write_text(md + "\n")
    if curve_figure(res, run.out / "recipe_curve.png"):
        print(f"learning curve: {run.out / 'recipe_curve.png'}")
    write_json_atomic(run.out / "recipe.json", res)


if __name__ == "__main__":
    main()
