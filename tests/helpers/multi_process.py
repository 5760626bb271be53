"""What the multi-process tests (tests/test_distributed.py, tests/test_multiprocess.py) launch: stage 1 on
procedural VQA as a stage file, and ``motvla fit`` on 2 CPU processes under a strategy fragment."""

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

from helpers.stages import ROOT, stage1_yaml
from motvla.data import write_shards
from motvla.data.formats import VQA_FORMAT
from motvla.data.procedural import procedural_sample

HELPERS_DIR = Path(
    __file__
).parent  # tests/helpers: the scripts the tests launch, and shard_report's callback
# DeepSpeed compiles a shared-memory communication op on first use (about a minute); keep it between runs
EXT_DIR = Path(os.environ.get("TORCH_EXTENSIONS_DIR", Path.home() / ".cache" / "motvla-torch-extensions"))


def procedural_stage1_yaml(tmp_path, steps: int) -> Path:
    """Stage 1 as shipped (debug preset, state token off) on procedural VQA, batches of 4."""
    data = tmp_path / "shapes"
    for split, n in (("train", 64), ("val", 13)):
        write_shards(data / split, lambda i, s=split: procedural_sample(i, split=s, image_size=32), n,
                     fmt=VQA_FORMAT, samples_per_shard=64, progress=False)  # fmt: skip
    cfg = stage1_yaml(tmp_path, data, steps)
    c = yaml.safe_load(cfg.read_text())
    c["data"]["init_args"].update(batch_size=4, samples_per_epoch=16)
    cfg.write_text(yaml.safe_dump(c))
    return cfg


def fit_on_2(cfg: Path, strategy: str, cwd: Path, *extra: str) -> subprocess.CompletedProcess:
    """``motvla fit`` of the stage file ``cfg`` on 2 CPU processes under configs/strategy/<strategy>.yaml, in ``cwd``
    (``extra``: more command-line arguments), with tests/helpers importable (:class:`shard_report.ShardReport`)."""
    env = {**os.environ, "PYTHONPATH": str(HELPERS_DIR), "TORCH_EXTENSIONS_DIR": str(EXT_DIR)}
    argv = [sys.executable, "-m", "motvla.cli", "fit", "--config", str(cfg)]
    argv += [f"--config={ROOT / 'configs' / 'strategy' / f'{strategy}.yaml'}"]
    argv += ["--trainer.accelerator=cpu", "--trainer.devices=2", *extra]
    return subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=cwd, env=env)


def reported_yaml(run: Path, steps: int, cfg: Path | None = None) -> Path:
    """A stage file (stage 1's on procedural VQA by default) for ``steps`` steps whose ranks write their
    :class:`shard_report.ShardReport` to ``run/report``."""
    cfg = cfg or procedural_stage1_yaml(run, steps)
    c = yaml.safe_load(cfg.read_text())
    c["trainer"]["callbacks"].append(report_callback(run))
    c["trainer"]["max_steps"] = steps
    cfg.write_text(yaml.safe_dump(c))
    return cfg


def strategy_run(tmp_path, strategy: str, steps: int = 4, cfg: Path | None = None) -> list[dict]:
    """:func:`reported_yaml` on 2 CPU processes under the strategy fragment; returns each rank's report."""
    cfg = reported_yaml(tmp_path, steps, cfg)
    extra = [f"--config={ROOT / 'configs' / 'strategy' / f'{strategy}.yaml'}"]
    if strategy == "deepspeed_zero3":
        # the shipped file keeps parameters under 1e5 elements whole on every process (DeepSpeed's default);
        # all of the debug preset's are that small, so partition every one to see the split
        ds = json.loads((ROOT / "configs" / "deepspeed" / "zero3.json").read_text())
        ds["zero_optimization"]["stage3_param_persistence_threshold"] = 0
        (tmp_path / "zero3.json").write_text(json.dumps(ds))
        extra.append(f"--trainer.strategy.init_args.config={tmp_path / 'zero3.json'}")
    env = {**os.environ, "PYTHONPATH": str(HELPERS_DIR), "TORCH_EXTENSIONS_DIR": str(EXT_DIR)}
    argv = [sys.executable, "-m", "motvla.cli", "fit", "--config", str(cfg), *extra]
    argv += ["--trainer.accelerator=cpu", "--trainer.devices=2"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr[-5000:]
    return reports(tmp_path)


def report_callback(run: Path) -> dict:
    """The :class:`shard_report.ShardReport` entry of a stage file, writing ``run/report/rank<k>.json``."""
    return {"class_path": "shard_report.ShardReport", "init_args": {"out": str(run / "report")}}


def reports(run: Path) -> list[dict]:
    """Each rank's :class:`shard_report.ShardReport` of the run in ``run``."""
    return [json.loads((run / "report" / f"rank{k}.json").read_text()) for k in range(2)]
