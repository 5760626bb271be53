"""The paper's manipulation table (its Table 2) in miniature: success per task and method, from the results of
``motvla evaluate --out``, with the paper's figures beside ours.

``motvla table --results '{MoTVLA: runs/eval/motvla, DP: runs/eval/dp}' --out runs/table`` writes ``table.md`` (tasks x
methods: success_once with its 95% Wilson interval and the paper's figure, and where both a MoTVLA and a DP column are
given, their difference with its 95% Newcombe interval), ``table.png`` (grouped bars with the intervals, the paper's
figures as markers), ``table.json``, and a W&B table and image (offline unless ``WANDB_MODE`` says otherwise).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from motvla.core.errors import ConfigError, DataError, MissingPathError
from motvla.core.files import write_json_atomic
from motvla.experiments.steps import StepRunner, done_record
from motvla.sim.intervals import newcombe, wilson

PAPER_TABLE2: dict[str, tuple[str, dict[str, float]]] = {
    "StackCube-v1": (
        "Cube Stacking",
        {"MoTVLA": 0.79, "pi0.5 KI": 0.30, "pi0": 0.02, "GR-MG": 0.14, "DP": 0.58},
    ),
    "PegInsertionSide-v1": (
        "Peg-in-Hole",
        {"MoTVLA": 0.40, "pi0.5 KI": 0.22, "pi0": 0.0, "GR-MG": 0.06, "DP": 0.24},
    ),
    "PullCubeTool-v1": (
        "L-Tool Pull",
        {"MoTVLA": 0.62, "pi0.5 KI": 0.36, "pi0": 0.28, "GR-MG": 0.10, "DP": 0.48},
    ),
}
"""The paper's Table 2 (simulation rows; success rates), by the ManiSkill task we run for each."""


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """``motvla evaluate --out DIR``'s results (the directory or its ``results.json``): one per task and checkpoint."""
    p = Path(path)
    f = p / "results.json" if p.is_dir() else p
    if not f.exists():
        raise MissingPathError(f"no evaluation results at {f}: run `motvla evaluate CKPT --out {p}` first")
    try:
        runs = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{f} is not the JSON `motvla evaluate` writes ({e}); rerun the evaluation") from e
    if not isinstance(runs, list) or not all(isinstance(r, dict) and "env_id" in r for r in runs):
        raise DataError(f"{f} is not a list of per-task results as `motvla evaluate --out` writes them")
    for i, r in enumerate(runs):
        _check_result(r, f"{f}, result {i} ({r.get('env_id')})")
    return runs


def _check_result(r: dict[str, Any], where: str) -> None:
    """Raises naming the key unless ``r`` is one task's result as `motvla evaluate` writes it: at least one
    episode, a per-episode record for each, with its success flags (a hand-edited or cut file is named, not
    tabulated as figures it does not hold)."""
    fix = "rerun `motvla evaluate --out` (a result is written whole, never edited)"
    n = r.get("episodes")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise DataError(f"{where}: 'episodes' is {n!r}, not a count of at least 1 episode; {fix}")
    per = r.get("per_episode")
    if not isinstance(per, list) or len(per) != n:
        got = f"{len(per)} records" if isinstance(per, list) else repr(type(per).__name__)
        raise DataError(f"{where}: 'per_episode' holds {got} for {n} episodes; {fix}")
    for j, e in enumerate(per):
        for k in ("success_once", "success_at_end"):
            if not isinstance(e, dict) or not isinstance(e.get(k), bool | int):
                raise DataError(f"{where}: per_episode[{j}] has no boolean {k!r}; {fix}")


def result_cell(r: dict[str, Any]) -> dict[str, Any]:
    """One evaluation result as a table cell: episodes, successes, success_once with its Wilson interval,
    success_at_end, errors (and the steering breakdown where there is one)."""
    n = int(r["episodes"])
    once = sum(bool(e["success_once"]) for e in r["per_episode"])
    end = sum(bool(e["success_at_end"]) for e in r["per_episode"])
    return {"episodes": n, "successes": once, "success_once": once / max(n, 1), "ci": wilson(once, n),
            "success_at_end": end / max(n, 1), "errors": r.get("errors", 0),
            **({"steering": r["steering"]} if r.get("steering") else {})}  # fmt: skip


def collect(methods: dict[str, str | Path | list[str | Path]]) -> dict[str, Any]:
    """``{method: results dir, or a list of them (one per task)}`` -> ``{"methods": [...], "tasks": {task: {method:
    cell}}}`` (every task any method was evaluated on; a method without a task leaves that cell empty). A results
    file with several checkpoints of one task (``motvla evaluate '[a.ckpt, b.ckpt]'``) gives one column per
    checkpoint, ``<method> @ <checkpoint stem>`` (``MoTVLA @ step003000``), in the order evaluated."""
    if not methods:
        raise ConfigError("no results given: pass --results '{MoTVLA: DIR, DP: DIR}'")
    tasks: dict[str, dict[str, Any]] = {}
    columns: list[str] = []
    for name, paths in methods.items():
        for path in paths if isinstance(paths, list | tuple) else [paths]:
            runs = read_results(path)
            per_task: dict[str, list[dict[str, Any]]] = {}
            for r in runs:
                per_task.setdefault(r["env_id"], []).append(r)
            for task, rs in per_task.items():
                stems = [Path(r["checkpoint"]).stem if r.get("checkpoint") else None for r in rs]
                if len(rs) > 1 and (None in stems or len(set(stems)) < len(stems)):
                    raise DataError(f"{path} has {len(rs)} results for {task} that name no distinct checkpoint; "
                                     "give one result per task and checkpoint")  # fmt: skip
                for r, stem in zip(rs, stems, strict=True):
                    col = f"{name} @ {stem}" if len(rs) > 1 else name
                    if col in tasks.get(task, {}):
                        raise DataError(
                            f"{col} has two results for {task} (the second in {path}); give one per task"
                        )
                    tasks.setdefault(task, {})[col] = result_cell(r)
                    if col not in columns:
                        columns.append(col)
        if not any(c == name or c.startswith(f"{name} @ ") for c in columns):
            columns.append(name)
    return {"methods": columns, "tasks": tasks}


def _paper(task: str, method: str) -> float | None:
    figures = PAPER_TABLE2.get(task, ("", {}))[1]
    method = method.split(" @ ")[0]  # one of several checkpoints of a method
    return next((v for k, v in figures.items() if k.lower() == method.lower()), None)


def _pair(methods: list[str]) -> tuple[str, str] | None:
    low = {m.lower(): m for m in methods}
    return (low["motvla"], low["dp"]) if "motvla" in low and "dp" in low else None


def markdown(table: dict[str, Any]) -> str:
    methods = table["methods"]
    pair = _pair(methods)
    head = ["Task", *methods] + ([f"{pair[0]} - {pair[1]} (95% CI)"] if pair else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, cells in table["tasks"].items():
        row = [f"{PAPER_TABLE2[task][0]} ({task})" if task in PAPER_TABLE2 else task]
        for m in methods:
            c = cells.get(m)
            paper = _paper(task, m)
            ours = (
                "not run"
                if c is None
                else f"{c['success_once']:.2f} [{c['ci'][0]:.2f}, {c['ci'][1]:.2f}] (n={c['episodes']})"
            )
            row.append(ours + ("" if paper is None else f" (paper {paper:.2f})"))
        if pair:
            a, b = cells.get(pair[0]), cells.get(pair[1])
            if a and b:
                d, lo, hi = newcombe(a["successes"], a["episodes"], b["successes"], b["episodes"])
                pa, pb = _paper(task, pair[0]), _paper(task, pair[1])
                row.append(
                    f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]" + ("" if pa is None else f" (paper {pa - pb:+.2f})")
                )
            else:
                row.append("–")
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines.append("Success: success_once on unseen seeds (from 1,000,000), 95% Wilson interval; the difference's interval "
                 "is Newcombe's (from the two Wilson intervals). Paper: its Table 2 (300 demos per task, distractors, "
                 "visual policy).")  # fmt: skip
    steered = [(t, m, c["steering"]) for t, cells in table["tasks"].items() for m, c in cells.items()
               if c.get("steering")]  # fmt: skip
    if steered:
        lines += ["", "Language steering: every seed played once with each target named in the prompt. Follows: of the "
                  "episodes in which a cube reached the goal, the share in which the first one there was the named one "
                  "(95% Wilson interval); a policy that ignores the words is near 0.5.", "",
                  "| Task | Method | Prompt names | Success | A cube placed | Follows (95% CI) |", "|---|---|---|---|---|---|"]  # fmt: skip
        for t, m, s in steered:
            for target, f in s.items():
                follows = (
                    "–"
                    if f["follows"] is None
                    else "{:.2f} [{:.2f}, {:.2f}]".format(f["follows"], *f["follows_ci95"])
                )
                lines.append(f"| {t} | {m} | {target} | {f['success_once']:.2f} (n={f['episodes']}) | "
                             f"{f['some_object_placed']} | {follows} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(table: dict[str, Any], path: Path) -> None:
    """Grouped bars per task (one per method) with their Wilson intervals; the paper's figures as black ticks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods, tasks = table["methods"], list(table["tasks"])
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(tasks), 3.6))
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        for j, t in enumerate(tasks):
            x = j + i * width
            c = table["tasks"][t].get(m)
            if c is not None:
                ax.bar(x, c["success_once"], width, color=f"C{i}", label=m if j == 0 else None)
                lo, hi = c["ci"]
                ax.errorbar(x, c["success_once"], yerr=[[c["success_once"] - lo], [hi - c["success_once"]]],
                            color="k", capsize=3)  # fmt: skip
            paper = _paper(t, m)
            if paper is not None:
                ax.plot([x - width / 2, x + width / 2], [paper, paper], color="k", lw=2,
                        label="paper" if (i, j) == (0, 0) else None)  # fmt: skip
    ax.set_xticks([j + width * (len(methods) - 1) / 2 for j in range(len(tasks))],
                  [PAPER_TABLE2[t][0] if t in PAPER_TABLE2 else t for t in tasks])  # fmt: skip
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success_once (95% CI)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(out: str | Path, table: dict[str, Any]) -> Path:
    """``table.md``, ``table.png`` and ``table.json`` in ``out``, and the table and figure to W&B (offline)."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    (d / "table.md").write_text(markdown(table))
    figure(table, d / "table.png")
    write_json_atomic(d / "table.json", table, indent=2)
    try:
        import wandb

        run = wandb.init(project="motvla", group="manipulation", name="manipulation/table", job_type="table",
                         dir=str(d), mode=os.environ.get("WANDB_MODE", "offline"), reinit="finish_previous")  # fmt: skip
        rows = wandb.Table(columns=["task", *table["methods"]])
        for t, cells in table["tasks"].items():
            rows.add_data(t, *[cells[m]["success_once"] if m in cells else None for m in table["methods"]])
        run.log({"manipulation/table": rows, "manipulation/figure": wandb.Image(str(d / "table.png"))})
        run.finish()
    except Exception as e:  # W&B is a view of the files above, which are written already
        print(f"[motvla table] W&B logging skipped: {e}")
    return d


# ---------------------------------------------------------------------- the whole table, one command

TABLE_TASKS = ("PickCube-v1", "StackCube-v1", "PickCubeChoice-v1")
"""The rows `motvla table --run` makes by default: the two tasks of the embedded default and the steering task."""
TABLE_DEMOS = {"PegInsertionSide-v1": 300, "PullCubeTool-v1": 300}
"""Demos kept for a task whose demos are missing (default 80; the paper's scale for the other two tasks)."""
METHODS = {"MoTVLA": "ae_dp_privileged", "DP": "ae_dp_privileged_dp"}
"""The table's columns and the stage file each is derived from (they differ only in the conditioning)."""


@dataclass
class TableRun(StepRunner):
    """``motvla table --run``: demos -> stage 1 -> h^DE caches -> each method x task -> evaluation -> the table.

    Every step is a ``motvla`` command with its outputs in ``<out>/<task>/<step>`` (``StepRunner``): a rerun skips
    what finished and resumes a cut-short fit. Stage 1 is ``backbone`` if given, else ``stages/de_sft.yaml`` trained
    once on the data root (``motvla data default``). A task's demos are taken from ``<data>/maniskill/<task dir>``
    when complete, else generated there (``demos`` kept, seeds tried until then: ``--until_kept``; the steering task's evaluation plays every seed with
    each target named)."""

    tasks: tuple[str, ...] = TABLE_TASKS
    demos: int | None = None
    """Demos kept for a task whose demos are missing (default :data:`TABLE_DEMOS`, else 80)."""
    distractors: int = 0
    backbone: str | None = None
    stage1_steps: int | None = None
    stage2_steps: int | None = None
    episodes: int = 100
    workers: int = 2
    target_token: bool = True
    """On a steered task (one with ``target_state_split``), MoTVLA reads the named object through the target token
    (``expert.state_split`` / ``target_parts``, beyond the paper); false = the paper's state space. DP is unchanged:
    it has no h^DE to choose by."""
    command: str = "motvla table --run"

    def _task_dir(self, env_id: str) -> str:
        from motvla.sim.envs import distractor_env_id

        return f"{self.data}/maniskill/{distractor_env_id(env_id, self.distractors)}"

    def demos_of(self, env_id: str) -> str:
        from motvla.sim.tasks import task

        task(env_id)  # an unknown task is named before anything runs
        d = self._task_dir(env_id)
        if not (Path(d) / "summary.json").is_file():
            n = self.demos or TABLE_DEMOS.get(env_id, 80)
            argv = ["data", "maniskill", "--env", f"[{env_id}]", "--episodes", str(n), "--out",
                    f"{self.data}/maniskill", "--workers", str(self.workers), "--distractors", str(self.distractors),
                    "--until_kept", "true"]  # fmt: skip
            self.step(env_id, "demos", argv)
        return d

    def stage1(self) -> str:
        if self.backbone:
            if not self.dry_run and not Path(self.backbone).exists():
                raise MissingPathError(
                    f"no stage-1 checkpoint at {self.backbone}; drop --backbone to train one"
                )
            return self.backbone

        def edit(cfg):
            # the domain expert learns every row's motion steps: a task it never saw (the steering task's blue cube)
            # gives h^DE that hardly tells its prompts apart (measured: 1.5% relative difference, and the policy on it
            # failed both prompts)
            data = cfg["data"]["init_args"]
            have = {s["shards"] for s in data["train"]}
            for env_id in self.tasks:
                d = self._task_dir(env_id)
                if f"{d}/vqa/train" not in have:
                    data["train"].append({"shards": f"{d}/vqa/train", "weight": 1.0})
                    data["val"].append({"shards": f"{d}/vqa/val", "name": f"robot/{env_id}"})

        ckpt, _, _ = self.fit("de_sft", "stage1", "fit", self.stage1_steps, edit)
        return str(ckpt)

    def stage_file(self, method: str, env_id: str, feats: dict[str, str] | None) -> dict[str, Any]:
        """The stage-2 file of ``method`` on ``env_id``: its data paths set, and on a steered task MoTVLA's target
        token (:attr:`target_token`); nothing else differs between methods."""
        from motvla.sim.tasks import task

        cfg = self.stage_config(METHODS[method], env_id, method.lower(), self.stage2_steps)
        m, data = cfg["model"]["init_args"], cfg["data"]["init_args"]
        m["backbone_ckpt"] = None  # MoTVLA's cache records its backbone; DP has none
        spec = task(env_id)
        if method == "MoTVLA" and self.target_token and spec.target_state_split:
            m["expert"] = {**(m.get("expert") or {}), "state_split": list(spec.target_state_split),
                           "target_parts": spec.target_parts}  # fmt: skip
        for split in ("train", "val"):
            data[split] = feats[split] if feats else f"{self._task_dir(env_id)}/episodes/{split}"
        return cfg

    def method(self, method: str, env_id: str, backbone: str | None) -> Path:
        from motvla.sim.tasks import task

        feats = None
        if METHODS[method] == "ae_dp_privileged":
            feats = {}
            for split in ("train", "val"):
                out = self.out / env_id / "features" / split
                argv = ["data", "cache-features", "--checkpoint", str(backbone), "--shards",
                        f"{self._task_dir(env_id)}/episodes/{split}", "--out", str(out)]  # fmt: skip
                self.step(env_id, f"features/{split}-cached", argv)
                feats[split] = str(out)
        cfg = self.stage_file(method, env_id, feats)
        path = self.write_config(cfg, env_id, method.lower())
        self.step(env_id, method.lower(), ["fit", "--config", str(path)], resumable=True)
        ckpt = self.out / env_id / method.lower() / "checkpoints" / "last.ckpt"
        ev = self.out / env_id / f"eval-{method.lower()}"
        argv = ["evaluate", str(ckpt), "--episodes", str(self.episodes), "--workers", str(self.workers),
                "--out", str(ev), *(["--steer", "true"] if task(env_id).targets else [])]  # fmt: skip
        self.step(env_id, f"eval-{method.lower()}", argv)
        return ev

    def __call__(self) -> dict[str, Any]:
        import time

        t0 = time.perf_counter()
        dirs = {task: self.demos_of(task) for task in self.tasks}
        backbone = self.stage1()
        evals: dict[str, list[Path]] = {m: [] for m in METHODS}
        for task in dirs:
            for m in METHODS:
                evals[m].append(self.method(m, task, backbone))
        if self.dry_run:
            return {"configs": sorted(str(p) for p in (self.out / "configs").glob("*.yaml"))}
        table = collect(evals)
        table["seconds"] = {
            str(p.parent.relative_to(self.out)): (done_record(p) or {}).get("seconds")
            for p in sorted(self.out.glob("**/.done.json"))
        }
        table["wall_seconds_this_call"] = round(time.perf_counter() - t0, 1)
        write(self.out, table)
        return table
