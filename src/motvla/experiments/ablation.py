"""``motvla ablate``: the paper's ablation table (its Table "Ablation study") in miniature, end to end.

The grid (:data:`VARIANTS`), every variant through the stages it has, from the same data and budget:

- ``generalist_only`` (the paper's "Bagel w/ DP"): the stage-0 generalist, no domain expert; the action expert
  is conditioned on the generalist's own hidden states at the prompt's last positions
  (:func:`motvla.inference.frames.generalist_features`), not on re-encoded text;
- ``scratch`` ("MoTVLA (scratch)"): a random generalist, frozen; domain expert and action expert trained;
- ``motvla`` ("MoTVLA"): the stage-0 generalist, frozen; domain expert trained; action expert on h^DE;
- ``finetuned``: the stage-0 generalist fine-tuned with the expert, also on the robot motion steps as dialogue
  (the paper's forgetting experiment: "we fine-tuned the generalist using the data originally intended for
  training the domain expert");
- ``dp``: a plain diffusion policy, no reasoning conditioning.

Every step is a ``motvla`` command (``fit``, ``test``, ``data cache-features``, ``evaluate``) run with a YAML
derived from the shipped stage file (written under ``<out>/configs``, so each run can be repeated alone), its
outputs in ``<out>/<variant>/<step>``. A finished step leaves ``.done.json`` (its command and seconds); a rerun
skips finished steps and resumes a cut-short ``fit`` from its ``last.ckpt``, so a grid cut short resumes. The W&B
runs (offline unless configured) are grouped by variant, named ``<variant>/<step>``.

What the table reports, per variant (the paper's rows, its numbers beside ours):

- slow reasoning: the generalist's teacher-forced token accuracy on the general set (shapes VQA + robot-scene
  descriptions, the analogue of ScienceQA) and on the robot motion steps (the analogue of P&P decomposition);
- fast reasoning: the domain expert's token accuracy on the same two sets (fast-mode samples);
- forgetting: the general-set slow accuracy before stage 1 (the stage-1 model before training) and after, and
  whether the generalist's predictions are the same, sample by sample (their digest);
- the stage-2 success rate on StackCube-v1 (privileged-state variant) on unseen seeds, with a 95% Wilson interval.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motvla.core.errors import ConfigError, DataError
from motvla.core.files import write_json_atomic
from motvla.experiments.steps import StepRunner, done_record
from motvla.sim.intervals import wilson


@dataclass(frozen=True)
class Variant:
    name: str
    label: str
    generalist: str
    """``stage0`` (the stage-0 generalist), ``random`` or ``none`` (no backbone)."""
    stage1: dict[str, Any] | None
    """Stage 1's model arguments (on top of stages/de_sft.yaml), or None: no domain expert."""
    conditioning: str
    """What the action expert is conditioned on: ``domain_expert``, ``generalist`` or ``none``."""
    robot_dialogue: bool = False
    """Stage 1 also trains the generalist on the robot motion steps as dialogue (the forgetting variant)."""
    paper: dict[str, float | None] = field(default_factory=dict)
    """The paper's figures for this column (its ablation table), by row key; missing: not in the paper."""


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(
            "generalist_only", "Generalist w/ DP (Bagel w/ DP)", "stage0", None, "generalist",
            paper={"slow_general": 0.9412, "slow_motion": 0.0168, "fast_general": None, "fast_motion": None,
                   "success": 0.0},
        ),
        Variant(
            "scratch", "MoTVLA (scratch)", "random", {"variant": "scratch"}, "domain_expert",
            paper={"slow_general": 0.0, "slow_motion": 0.0, "fast_general": 0.17, "fast_motion": 0.1208,
                   "success": 0.0},
        ),
        Variant(
            "motvla", "MoTVLA", "stage0", {"variant": "expert"}, "domain_expert",
            paper={"slow_general": 0.9412, "slow_motion": 0.0168, "fast_general": 0.9099, "fast_motion": 0.8241,
                   "success": 0.78},
        ),
        Variant(
            "finetuned", "MoTVLA, generalist fine-tuned", "stage0",
            {"variant": "generalist", "slow_loss_weight": 1.0}, "domain_expert", robot_dialogue=True,
        ),
        Variant("dp", "Plain DP", "none", None, "none"),
    )
}  # fmt: skip
TASKS = ("PickCube-v1", "StackCube-v1")
POLICY_TASK = "StackCube-v1"


@dataclass
class Grid(StepRunner):
    variants: tuple[str, ...] = tuple(VARIANTS)
    state_dim: int = 0
    stage0_steps: int | None = None
    stage1_steps: int | None = None
    stage2_steps: int | None = None
    episodes: int = 100
    policy: bool = True

    def _eval_sources(self, slow_only: bool) -> list[dict[str, Any]]:
        """The held-out sets of the table: the general set (shapes VQA + robot-scene descriptions) and the robot
        motion steps, scored fast (names ``fast/...``, the fast-mode samples) and slow (every sample as dialogue)."""
        sets = {
            "shapes": [f"{self.data}/shapes/val"],
            "scenes": [f"{self.data}/maniskill/{t}/scenes/val" for t in TASKS],
            "motion": [f"{self.data}/maniskill/{t}/vqa/val" for t in TASKS],
        }
        out = []
        if not slow_only:
            out += [{"shards": s, "name": f"fast/{k}"} for k, v in sets.items() for s in v]
        out += [{"shards": s, "name": k, "answer_mode": "slow"} for k, v in sets.items() for s in v]
        return out

    def _test_file(self, cfg: dict[str, Any], variant: str, step: str, slow_only: bool) -> dict[str, Any]:
        cfg = json.loads(json.dumps(cfg))
        d = self.out / variant / step
        cfg["trainer"]["default_root_dir"] = str(d)
        log = cfg["trainer"].get("logger") or {}
        if "WandbLogger" in str(log.get("class_path", "")):
            log["init_args"].update(save_dir=str(d), name=f"{variant}/{step}", job_type=step)
        cfg["trainer"]["limit_test_batches"] = None
        cfg["model"]["init_args"]["max_val_records"] = 1_000_000  # every held-out sample scored
        cfg["trainer"]["callbacks"] = [
            cb
            for cb in cfg["trainer"]["callbacks"]
            if not cb["class_path"].endswith(("ModelCheckpoint", "OutputDirLock"))
        ]
        cfg["data"]["init_args"]["val"] = self._eval_sources(slow_only)
        return cfg

    def _test(self, cfg: dict[str, Any], variant: str, step: str, ckpt: Path | None, slow_only: bool) -> None:
        path = self.write_config(self._test_file(cfg, variant, step, slow_only), variant, step)
        self.step(
            variant, step, ["test", "--config", str(path), *(["--ckpt_path", str(ckpt)] if ckpt else [])]
        )

    def stage0(self) -> Path:
        def edit(cfg):
            cfg["data"]["init_args"]["val"] = self._eval_sources(slow_only=True)

        ckpt, cfg, _ = self.fit("generalist_pretrain", "stage0", "fit", self.stage0_steps, edit)
        self._test(cfg, "stage0", "test", ckpt, slow_only=True)
        return ckpt

    def stage1(self, v: Variant, stage0: Path | None) -> Path:
        def edit(cfg):
            m = cfg["model"]["init_args"]
            m.update(v.stage1)
            m["model_overrides"] = {**(m.get("model_overrides") or {}), "state_dim": self.state_dim}
            if v.generalist == "stage0":
                m.update(preset=None, generalist_ckpt=str(stage0))
            if v.robot_dialogue:
                train = cfg["data"]["init_args"]["train"]
                train += [
                    {"shards": f"{self.data}/maniskill/{t}/vqa/train", "weight": 1.0, "answer_mode": "slow"}
                    for t in TASKS
                ]

        ckpt, cfg, _ = self.fit("de_sft", v.name, "stage1", self.stage1_steps, edit)
        # the same sources as "after", so the same batches: the digests are compared bit for bit, and batches of
        # other samples pad (and so round) differently
        self._test(cfg, v.name, "before", None, slow_only=False)
        self._test(cfg, v.name, "after", ckpt, slow_only=False)
        return ckpt

    def stage2(self, v: Variant, backbone: Path | None) -> Path:
        feats = {}
        if v.conditioning != "none":
            for split in ("train", "val"):
                out = self.out / v.name / "features" / split
                argv = ["data", "cache-features", "--checkpoint", str(backbone), "--shards",
                        f"{self.data}/maniskill/{POLICY_TASK}/episodes/{split}", "--out", str(out),
                        "--conditioning", v.conditioning]  # fmt: skip
                self.step(v.name, f"features/{split}-cached", argv)
                feats[split] = str(out)

        def edit(cfg):
            m, data = cfg["model"]["init_args"], cfg["data"]["init_args"]
            m["backbone_ckpt"] = None
            if v.conditioning == "none":
                m["hde"] = "none"
                data.update(use_hde=False, prompt_choice="first")
                for split in ("train", "val"):
                    data[split] = f"{self.data}/maniskill/{POLICY_TASK}/episodes/{split}"
            else:
                data.update(train=feats["train"], val=feats["val"])

        ckpt, _, _ = self.fit("ae_dp_privileged", v.name, "stage2", self.stage2_steps, edit)
        return ckpt

    def evaluate(self, v: Variant, ckpt: Path) -> None:
        out = self.out / v.name / "eval"
        self.step(
            v.name, "eval", ["evaluate", str(ckpt), "--episodes", str(self.episodes), "--out", str(out)]
        )

    def __call__(self) -> dict[str, Any]:
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ConfigError(f"unknown variants {unknown}; the grid has {list(VARIANTS)}")
        t0 = time.perf_counter()
        chosen = [VARIANTS[v] for v in self.variants]
        stage0 = self.stage0() if any(v.generalist == "stage0" for v in chosen) else None
        for v in chosen:
            backbone = stage0 if v.conditioning == "generalist" else None
            if v.stage1 is not None:
                backbone = self.stage1(v, stage0)
            if self.policy:
                ckpt = self.stage2(v, backbone)
                if self.episodes > 0:
                    self.evaluate(v, ckpt)
        if self.dry_run:
            return {"configs": sorted(str(p) for p in (self.out / "configs").glob("*.yaml"))}
        results = collect(self.out, self.variants)
        results["wall_seconds_this_call"] = round(time.perf_counter() - t0, 1)
        write_table(self.out, results)
        return results


# What later steps read from a finished step: recorded in its .done.json, a rerun that finds one gone runs the step
# again (intermediate checkpoints, logs and W&B files may be deleted to save space without that)


# ---------------------------------------------------------------------- the table


def _metrics(path: Path) -> dict[str, Any] | None:
    f = path / "test_metrics.json"
    if not f.is_file():
        return None
    m = _read_json(f, "the reasoning test's metrics")
    for k in ("tokens", "prediction_digest"):
        if not isinstance(m.get(k, {}), dict):
            raise DataError(
                f"{f}: {k!r} is not the mapping `motvla test` writes; delete {f.parent} and rerun"
            )
    return m


def _read_json(f: Path, what: str) -> Any:
    try:
        return json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"cannot read {what} {f} ({e}); delete {f.parent} and rerun to make it again") from e


GENERAL = ("shapes", "scenes")
"""The general set: the procedural shapes VQA and the robot-scene descriptions."""


def _acc(m: dict[str, Any], sources: tuple[str, ...]) -> float | None:
    """Token accuracy over ``sources`` together (their target tokens pooled), None if none was scored."""
    tokens = [m.get("tokens", {}).get(s) for s in sources]
    tokens = [t for t in tokens if t is not None]
    if not tokens or sum(t[1] for t in tokens) == 0:
        return None
    return sum(t[0] for t in tokens) / sum(t[1] for t in tokens)


def _digest(m: dict[str, Any], sources: tuple[str, ...]) -> tuple | None:
    got = tuple(m["prediction_digest"].get(s) for s in sources)
    return None if any(g is None for g in got) else got


def collect(out: Path, variants: tuple[str, ...] = tuple(VARIANTS)) -> dict[str, Any]:
    """The table's figures from a grid's outputs (whatever part of it has run)."""
    rows: dict[str, dict[str, Any]] = {}
    stage0 = _metrics(out / "stage0" / "test")
    seconds: dict[str, float] = {}
    for done in sorted(out.glob("*/**/.done.json")):
        rec = done_record(done)
        if rec is not None and isinstance(rec.get("seconds"), int | float):
            seconds[str(done.parent.relative_to(out))] = rec["seconds"]
    for name in variants:
        v = VARIANTS[name]
        r: dict[str, Any] = {}
        after = _metrics(out / name / "after")
        before = _metrics(out / name / "before")
        if v.stage1 is None and v.generalist == "stage0":
            after = before = stage0  # no stage 1: the generalist is stage 0's, untouched
        slow_general = tuple(f"slow/{s}" for s in GENERAL)
        if after is not None:
            r["slow_general"] = _acc(after, slow_general)
            r["slow_motion"] = _acc(after, ("slow/motion",))
            if v.stage1 is not None:
                r["fast_general"] = _acc(after, tuple(f"fast/{s}" for s in GENERAL))
                r["fast_shapes"] = _acc(after, ("fast/shapes",))
                r["fast_motion"] = _acc(after, ("fast/motion",))
        if before is not None and after is not None:
            r["slow_general_before"] = _acc(before, slow_general)
            b, a = _digest(before, slow_general), _digest(after, slow_general)
            r["generalist_unchanged"] = b is not None and b == a
        ev = out / name / "eval" / "results.json"
        if ev.is_file():
            from motvla.experiments.manipulation import read_results

            res = read_results(ev)[0]
            n = res["episodes"]
            k = sum(bool(e.get("success_once")) for e in res["per_episode"])
            r["success"] = res["success_once"]
            r["success_ci"] = wilson(k, n)
            r["success_at_end"] = res["success_at_end"]
            r["episodes"] = n
        rows[name] = r
    return {"rows": rows, "seconds": seconds, "total_seconds": round(sum(seconds.values()), 1)}


ROWS = (
    ("Slow reasoning", "general set (TA)", "slow_general"),
    ("Slow reasoning", "robot motion steps (TA)", "slow_motion"),
    ("Fast reasoning", "general set (TA)", "fast_general"),
    ("Fast reasoning", "of which the shapes VQA (stage 1 trains on it)", "fast_shapes"),
    ("Fast reasoning", "robot motion steps (TA)", "fast_motion"),
    ("Forgetting", "general set slow TA before stage 1", "slow_general_before"),
    ("Forgetting", "generalist predictions unchanged", "generalist_unchanged"),
    ("Diffusion policy", f"{POLICY_TASK} success (95% CI)", "success"),
)
COMPONENTS = {
    "generalist_only": ("stage 0, frozen", "N/A"),
    "scratch": ("random, frozen", "fine-tuned"),
    "motvla": ("stage 0, frozen", "fine-tuned"),
    "finetuned": ("stage 0, fine-tuned", "fine-tuned"),
    "dp": ("N/A", "N/A"),
}
"""The generalist and domain expert of each variant; its action expert is fine-tuned where the grid ran stage 2."""


def _cell(r: dict[str, Any], key: str, paper: dict[str, float | None]) -> str:
    v = r.get(key)
    if key == "generalist_unchanged":
        text = "–" if v is None else ("yes (bit-identical)" if v else "no")
    elif v is None:
        text = "N/A" if key.startswith("fast") else "–"
    elif key == "success":
        lo, hi = r["success_ci"]
        text = f"{v:.2f} [{lo:.2f}, {hi:.2f}] (n={r['episodes']})"
    else:
        text = f"{v:.3f}"
    if key in paper:
        p = paper[key]
        text += " (paper: N/A)" if p is None else f" (paper {p:.2f})"
    return text


def markdown(results: dict[str, Any]) -> str:
    names = list(results["rows"])
    head = "| | | " + " | ".join(VARIANTS[n].label for n in names) + " |"
    lines = [head, "|---|---|" + "---|" * len(names)]
    for i, part in enumerate(
        ("Generalist (slow reasoning)", "Domain expert (fast reasoning)", "Action expert")
    ):
        if i < 2:
            cells = [COMPONENTS[n][i] for n in names]
        else:  # trained only where the grid ran stage 2 (not with --policy false)
            cells = ["fine-tuned" if "success" in results["rows"][n] else "not run" for n in names]
        lines.append(f"| Component | {part} | " + " | ".join(cells) + " |")
    for group, label, key in ROWS:
        cells = [_cell(results["rows"][n], key, VARIANTS[n].paper) for n in names]
        lines.append(f"| {group} | {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "TA: teacher-forced token accuracy on held-out samples (slow: the generalist's next-token predictions of "
        "the answer as dialogue; fast: the domain expert's one-pass decoding at the queries). General set: the "
        "procedural shapes VQA and the robot-scene descriptions (the analogue of ScienceQA); robot motion steps: "
        "PickCube-v1 and StackCube-v1 (the analogue of P&P motion decomposition). Success: success_once on unseen "
        "seeds, 95% Wilson interval. Paper figures from its ablation table (token accuracies as fractions)."
    )
    secs = results.get("seconds") or {}
    if secs:
        lines.append("")
        lines.append(f"CPU time of the steps run: {results['total_seconds'] / 60:.1f} min in all. " + ", ".join(
            f"{k} {v / 60:.1f} min" for k, v in secs.items()
        ))  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(results: dict[str, Any], path: Path) -> None:
    """Grouped bars: each measurement (slow / fast TA on the two sets, success) per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("slow_general", "slow TA\ngeneral"), ("slow_motion", "slow TA\nmotion"),
            ("fast_general", "fast TA\ngeneral"), ("fast_motion", "fast TA\nmotion"), ("success", "success\n" + POLICY_TASK)]  # fmt: skip
    names = list(results["rows"])
    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / max(1, len(names))
    for i, n in enumerate(names):
        r = results["rows"][n]
        vals = [r.get(k) if r.get(k) is not None else 0.0 for k, _ in keys]
        xs = [j + i * width for j in range(len(keys))]
        bars = ax.bar(xs, vals, width, label=VARIANTS[n].label)
        if r.get("success_ci"):
            lo, hi = r["success_ci"]
            ax.errorbar(
                xs[-1], r["success"], yerr=[[r["success"] - lo], [hi - r["success"]]], color="k", capsize=3
            )
        for b, (k, _) in zip(bars, keys, strict=True):
            if r.get(k) is None:
                ax.text(b.get_x() + b.get_width() / 2, 0.02, "n/a", ha="center", fontsize=6, rotation=90)
    ax.set_xticks([j + width * (len(names) - 1) / 2 for j in range(len(keys))], [lbl for _, lbl in keys])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("token accuracy / success rate")
    ax.set_title("MoTVLA ablation in miniature (embedded default, CPU)")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_table(out: Path, results: dict[str, Any]) -> None:
    """``<out>/ablation.md``, ``ablation.png`` and ``ablation.json``; logged to W&B (offline) as a table and image."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.md").write_text(markdown(results))
    figure(results, out / "ablation.png")
    write_json_atomic(out / "ablation.json", results, indent=2, default=str)
    try:
        import wandb

        run = wandb.init(project="motvla", group="ablation", name="ablation/table", job_type="table",
                         dir=str(out), mode=os.environ.get("WANDB_MODE", "offline"), reinit="finish_previous")  # fmt: skip
        names = list(results["rows"])
        table = wandb.Table(columns=["row", *names])
        for group, label, key in ROWS:
            table.add_data(f"{group}: {label}", *[_cell(results["rows"][n], key, {}) for n in names])
        run.log({"ablation/table": table, "ablation/figure": wandb.Image(str(out / "ablation.png"))})
        run.finish()
    except Exception as e:  # W&B is a view of the files above, which are written already
        print(f"[motvla ablate] W&B logging of the table failed ({type(e).__name__}: {e})", file=sys.stderr)
