"""The step runner the experiments share and benchmarks build on: a resumable pipeline of ``motvla`` commands, each
step's stage file derived from a shipped one (:func:`stage_path`, :func:`redirect_run`, :meth:`StepRunner.stage_config`)
and written under ``<out>/configs``, each step skipped when a ``.done.json`` records it finished and its outputs are
still there, a cut-short ``fit`` resumed from its ``last.ckpt``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from motvla.core.errors import ConfigError, MissingPathError, MotvlaError
from motvla.core.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[3]


class StepFailed(MotvlaError, RuntimeError):
    """A ``motvla`` command of a pipeline exited non-zero; its own error is printed above, and rerunning the
    pipeline resumes after the last finished step."""


def stage_path(name: str) -> Path:
    """``stages/<name>.yaml``: the working directory's (a checkout where the command runs), else the one beside the
    package (an editable install run from elsewhere)."""
    for root in (Path.cwd(), ROOT):
        p = root / "stages" / f"{name}.yaml"
        if p.is_file():
            return p
    raise MissingPathError(
        f"no stages/{name}.yaml in {Path.cwd()} or {ROOT}: run the command from the motvla checkout (its stages/ "
        "holds the shipped stage files)"
    )


def redirect_run(
    cfg: dict[str, Any], run_dir: Path, group: str, step: str, steps: int | None = None
) -> dict[str, Any]:
    """A stage file's trainer pointed at ``run_dir`` (its root, W&B save dir and names ``<group>/<step>``, checkpoint
    dir), ``max_steps`` set when ``steps`` is given, and the end-of-fit rollout callback dropped: a derived run is
    evaluated on its own seeds by ``motvla evaluate``. Edits ``cfg`` in place and returns it."""
    t = cfg["trainer"]
    t["default_root_dir"] = str(run_dir)
    if steps is not None:
        t["max_steps"] = steps
        t["val_check_interval"] = min(int(t.get("val_check_interval") or steps), steps)
    log = t.get("logger") or {}
    if "WandbLogger" in str(log.get("class_path", "")):
        log["init_args"].update(save_dir=str(run_dir), group=group, name=f"{group}/{step}", job_type=step)
    callbacks = []
    for cb in t.get("callbacks") or []:
        if cb["class_path"].endswith("ModelCheckpoint"):
            cb["init_args"]["dirpath"] = str(run_dir / "checkpoints")
        if cb["class_path"].endswith("RolloutEvaluation"):
            continue
        callbacks.append(cb)
    t["callbacks"] = callbacks
    return cfg


def set_dotted(cfg: dict[str, Any], key: str, value: Any) -> None:
    """``cfg[a][b][c] = value`` for ``key`` ``a.b.c``, making the dicts on the way."""
    node = cfg
    *parents, last = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value


@dataclass
class StepRunner:
    """A resumable pipeline of ``motvla`` commands (the ablation grid's, the manipulation table's): each step's
    stage file derived from a shipped one and written under ``<out>/configs``, its outputs in
    ``<out>/<group>/<step>``, a ``.done.json`` when it finished, a cut-short ``fit`` resumed from its ``last.ckpt``."""

    out: Path
    data: str = "data/default"
    overrides: tuple[str, ...] = ()
    """``key=value`` (dotted, YAML values) applied to every derived stage file, e.g. ``data.init_args.num_workers=0``;
    ``PATTERN:key=value`` only to those whose name (``<variant>-<step>``, as under ``<out>/configs``) matches the shell
    pattern, e.g. ``*-motvla:model.init_args.expert.hde_global=true`` for the table's MoTVLA column alone."""
    dry_run: bool = False
    """Write every step's stage file and print its command, run nothing (the variants as configs)."""
    run: Callable[[list[str]], None] | None = None
    """How a ``motvla`` command runs (argv without the program name); default a subprocess."""
    log: Callable[[str], None] = print
    command: str = "motvla ablate"
    """The command this pipeline is (its log lines and its resume hint)."""

    # ------------------------------------------------------------------ configs

    def data_path(self, p: str) -> str:
        return p.replace("data/default", self.data, 1) if p.startswith("data/default") else p

    def stage_config(self, name: str, variant: str, step: str, steps: int | None) -> dict[str, Any]:
        cfg = redirect_run(
            yaml.safe_load(stage_path(name).read_text()), self.out / variant / step, variant, step, steps
        )
        data = cfg["data"]["init_args"]
        for k in ("train", "val"):
            if isinstance(data.get(k), list):
                for src in data[k]:
                    src["shards"] = self.data_path(src["shards"])
            elif isinstance(data.get(k), str):
                data[k] = self.data_path(data[k])
        return cfg

    def apply_overrides(self, cfg: dict[str, Any], name: str = "") -> dict[str, Any]:
        import fnmatch

        for item in self.overrides:
            key, _, value = item.partition("=")
            if not _:
                raise ConfigError(f"an override is [PATTERN:]key=value (dotted key), got {item!r}")
            pattern, colon, dotted = key.partition(":")
            if colon:
                if not fnmatch.fnmatchcase(name, pattern):
                    continue
                key = dotted
            set_dotted(cfg, key, yaml.safe_load(value))
        return cfg

    def write_config(self, cfg: dict[str, Any], variant: str, step: str) -> Path:
        path = self.out / "configs" / f"{variant}-{step}.yaml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(self.apply_overrides(cfg, path.stem), sort_keys=False))
        return path

    # ------------------------------------------------------------------ running

    def run_motvla(self, argv: list[str]) -> None:
        if self.run is not None:
            self.run(argv)
            return
        cmd = [sys.executable, "-m", "motvla.cli", *argv]
        r = subprocess.run(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if r.returncode != 0:
            raise StepFailed(
                f"`motvla {' '.join(argv)}` failed (exit {r.returncode}); rerun `{self.command}` to resume"
            )

    def step(self, variant: str, step: str, argv: list[str], resumable: bool = False) -> dict[str, Any]:
        d = self.out / variant / step
        done = d / ".done.json"
        if done.is_file():
            rec = done_record(done)
            gone = None if rec is None else [p for p in rec.get("outputs", []) if not Path(p).exists()]
            if rec is not None and not gone:
                return rec
            why = f"its outputs {gone[:3]} are gone" if gone else "its record is unreadable"
            self.log(f"[{self.command}] {variant}/{step}: finished before, but {why}: running it again")
            done.unlink()
        if resumable and (d / "checkpoints" / "last.ckpt").exists():
            argv = [*argv, "--ckpt_path", str(d / "checkpoints" / "last.ckpt")]
            self.log(f"[{self.command}] {variant}/{step}: resuming from its last.ckpt")
        self.log(f"[{self.command}] {variant}/{step}: motvla {' '.join(argv)}")
        if self.dry_run:
            return {"argv": argv}
        t0 = time.perf_counter()
        self.run_motvla(argv)
        rec = {"argv": argv, "seconds": round(time.perf_counter() - t0, 1), "outputs": _outputs(d, argv)}
        d.mkdir(parents=True, exist_ok=True)
        write_json_atomic(done, rec)
        return rec

    def fit(self, stage: str, variant: str, step: str, steps: int | None, edit) -> tuple[Path, dict, Path]:
        cfg = self.stage_config(stage, variant, step, steps)
        edit(cfg)
        path = self.write_config(cfg, variant, step)
        self.step(variant, step, ["fit", "--config", str(path)], resumable=True)
        return self.out / variant / step / "checkpoints" / "last.ckpt", cfg, path


_KEPT_OUTPUTS = ("last.ckpt", "results.json", "test_metrics.json", "manifest.json")


def _outputs(d: Path, argv: list[str]) -> list[str]:
    """The files under the step's directory and under its ``--out`` (a data or feature directory elsewhere) that a
    later step reads (:data:`_KEPT_OUTPUTS`), as absolute paths."""
    roots = [d]
    for flag in ("--out", "--dir"):
        if flag in argv[:-1]:
            roots.append(Path(argv[argv.index(flag) + 1]))
    found = {str(p.resolve()) for r in roots if r.exists() for n in _KEPT_OUTPUTS for p in r.rglob(n)}
    return sorted(found)


def done_record(done: Path) -> dict[str, Any] | None:
    """A step's ``.done.json``, or None if it cannot be read (the step is run again)."""
    try:
        rec = json.loads(done.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) else None
