"""Small input mistakes that used to go unnoticed or be found late (issue #14 item 7): an unresolved
``${oc.env:...}`` on the command line, a manifest counting fewer samples than its shard holds, an unknown
``motvla data maniskill`` env id after the earlier tasks were generated, a METEOR JVM outliving a killed run,
and missing stage inputs whose error named the path but not the command that makes it."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import make_trainer
from helpers.episodes import small_episode
from motvla.cli import main
from motvla.cli.config_checks import UnresolvedInterpolation, check_unresolved
from motvla.data import EpisodeDataModule, Source, VQADataModule, write_shards
from motvla.data.formats import EPISODE_FORMAT, Episode
from motvla.data.pipeline import BadDataTracker, shard_pipeline
from motvla.data.shards import shard_counts, shard_urls
from motvla.data.stats import compute_episode_stats

# ---------------------------------------------------------------------------------------------- (e) interpolation

BORING = """
seed_everything: 0
model:
  class_path: lightning.pytorch.demos.boring_classes.BoringModel
data:
  class_path: lightning.pytorch.demos.boring_classes.BoringDataModule
trainer:
  accelerator: cpu
  max_steps: 1
  limit_val_batches: 1
  logger: false
  enable_checkpointing: false
  enable_progress_bar: false
  default_root_dir: run
"""


def test_check_unresolved_names_the_key_and_the_variable(monkeypatch):
    monkeypatch.delenv("MOTVLA_UNSET_ROOT", raising=False)
    cfg = {
        "trainer": {
            "max_steps": 2,
            "default_root_dir": "${oc.env:MOTVLA_UNSET_ROOT}/run",
            "callbacks": [{"init_args": {"dirpath": "${oc.env:MOTVLA_UNSET_ROOT}/ckpt"}}],
        }
    }
    with pytest.raises(UnresolvedInterpolation) as e:
        check_unresolved(cfg)
    msg = str(e.value)
    assert msg.startswith(
        "trainer.default_root_dir holds the unresolved interpolation ${oc.env:MOTVLA_UNSET_ROOT}"
    )
    assert "(also in ['trainer.callbacks[0].init_args.dirpath'])" in msg
    assert "the environment variable MOTVLA_UNSET_ROOT is not set: set it" in msg and "pass the value" in msg
    assert isinstance(e.value, ValueError)
    monkeypatch.setenv("MOTVLA_UNSET_ROOT", "/tmp")  # set, but a command-line value is never interpolated
    with pytest.raises(
        UnresolvedInterpolation, match=r'not interpolated: pass the value itself \(e\.g\. "\$MOTVLA'
    ):
        check_unresolved(cfg)
    check_unresolved({"a": "step{step:06d}", "b": [1, None, "$HOME"], "c": {"d": 2.0}})  # nothing to refuse


def test_an_unresolved_interpolation_on_the_fit_command_line_makes_no_folder(tmp_path, monkeypatch, capsys):
    """``motvla fit --trainer.default_root_dir '${oc.env:UNSET}/run'`` is a one-line error (exit 2) naming the
    key and the variable; it used to train into a folder literally named ``${oc.env:UNSET}``."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MOTVLA_UNSET_ROOT", raising=False)
    (tmp_path / "boring.yaml").write_text(BORING)
    with pytest.raises(SystemExit) as e:
        main(["fit", "--config", "boring.yaml", "--trainer.default_root_dir=${oc.env:MOTVLA_UNSET_ROOT}/run"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "motvla fit: error:" in err and "trainer.default_root_dir" in err
    assert "MOTVLA_UNSET_ROOT is not set" in err
    assert not [p for p in tmp_path.rglob("*") if "${" in p.name]


# ---------------------------------------------------------------------------------------------- (f) shard counts


def _episode(i: int) -> Episode:
    return small_episode(i, T=4)


def _episodes(path: Path, n: int = 4, **extra) -> Path:
    write_shards(path, _episode, n, fmt=EPISODE_FORMAT, prefix="ep", samples_per_shard=4, progress=False,
                 extra=extra or None)  # fmt: skip
    compute_episode_stats(path, progress=False)
    return path


def test_a_shard_holding_more_samples_than_its_manifest_counts_is_recorded(tmp_path):
    d = _episodes(tmp_path / "eps")
    m = json.loads((d / "manifest.json").read_text())
    m["shards"][0]["count"] = 2  # a stale manifest: the shard was rewritten with 4 samples after it
    (d / "manifest.json").write_text(json.dumps(m))
    tracker = BadDataTracker(1.0, min_samples=1, name="eps")
    pipe = shard_pipeline(
        shard_urls(str(d)), tracker=tracker, decode=Episode.from_wds, resample=False, shuffle_buffer=0, seed=0,
        expected=shard_counts(str(d)),
    )  # fmt: skip
    assert len(list(pipe)) == 4
    assert tracker.bad == 2 and tracker.good == 4
    ex = tracker.examples[0]
    assert str(d / "ep-000000.tar") in ex and "shard holds 4 samples but its manifest lists 2" in ex


# ---------------------------------------------------------------------------------------------- (g) maniskill args


def test_data_maniskill_checks_every_env_id_before_generating(tmp_path, monkeypatch, capsys):
    import motvla.sim.dataset as dataset
    from motvla.sim.tasks import task

    made = []

    def fake_build(out, env_id, *a, **kw):
        task(env_id)  # what the real one checks first
        made.append(env_id)
        return {"env_id": env_id}

    monkeypatch.setattr(dataset, "build_task_data", fake_build)
    argv = ["data", "maniskill", "--env", "PickCube-v1", "Nope-v1", "StackCube-v1", "Bad-v2", "--episodes", "4",
            "--workers", "1", "--out", str(tmp_path / "out")]  # fmt: skip
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert (
        "unknown env id(s) ['Nope-v1', 'Bad-v2']" in err
        and "'PickCube-v1'" in err
        and "'StackCube-v1'" in err
    )
    assert made == [] and not (tmp_path / "out").exists()  # nothing was generated before the error
    with pytest.raises(SystemExit):
        main(["data", "maniskill", "--env", "PickCube-v1", "--episodes", "1", "--vqa-stride", "0",
              "--hold_steps", "-2", "--out", str(tmp_path / "out")])  # fmt: skip
    err = capsys.readouterr().err
    assert "--episodes 1 leaves no training demos" in err and "--vqa_stride must be >= 1, got 0" in err
    assert "--hold_steps must be >= 0, got -2" in err
    assert made == []


# ---------------------------------------------------------------------------------------------- (h) METEOR's JVM

_CHILD = """
import os, sys, time
from motvla.train.callbacks.reasoning_metrics import CaptionScorer
scorer = CaptionScorer(meteor=True)
holder = os.fork()  # holds the JVM's stdin open, as a forked dataloader worker does
if holder == 0:
    time.sleep(120)
    os._exit(0)
print(scorer.meteor.meteor_p.pid, holder, flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")  # a zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.skipif(shutil.which("java") is None, reason="METEOR needs java (a JRE) on PATH")
def test_the_meteor_jvm_dies_with_a_killed_parent():
    """SIGKILL of the process that started METEOR (no Python clean-up runs) takes its JVM with it, even while
    another process (here a forked child, in training a dataloader worker) keeps the JVM's stdin open; the JVM
    used to stay until that process ended, or for good."""
    pytest.importorskip("pycocoevalcap")
    p = subprocess.Popen([sys.executable, "-c", _CHILD], stdout=subprocess.PIPE, text=True)
    jvm = holder = None
    try:
        jvm, holder = (int(x) for x in p.stdout.readline().split())
        assert _alive(jvm)
        p.send_signal(signal.SIGKILL)
        p.wait()
        deadline = time.monotonic() + 5
        while _alive(jvm) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(jvm), f"the METEOR JVM (pid {jvm}) outlived its killed parent"
    finally:
        p.kill()
        for pid in (holder, jvm):
            if pid is not None and _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_the_scorer_closes_its_jvm_when_closed_or_on_a_failed_run():
    pytest.importorskip("pycocoevalcap")
    if shutil.which("java") is None:
        pytest.skip("METEOR needs java (a JRE) on PATH")
    from motvla.train.callbacks.reasoning_metrics import CaptionScorer, ReasoningMetrics

    cb = ReasoningMetrics(check_generalist=False)
    cb._scorer = CaptionScorer(meteor=True)
    jvm = cb._scorer.meteor.meteor_p
    cb.on_exception(None, None, RuntimeError("a failed run"))  # a run that fails never reaches teardown
    assert cb._scorer is None and jvm.poll() is not None
    scorer = CaptionScorer(meteor=True)
    jvm = scorer.meteor.meteor_p
    scorer.close()
    scorer.close()  # idempotent
    assert jvm.poll() is not None


# ---------------------------------------------------------------------------------------------- (i) missing inputs


def test_missing_stage_2_inputs_name_the_command_that_makes_them(tmp_path):
    cache = tmp_path / "runs" / "features" / "PickCube-v1" / "train"
    with pytest.raises(FileNotFoundError) as e:
        EpisodeDataModule(str(cache), use_hde=True).setup()
    assert (
        "make the feature cache with `motvla data cache-features --checkpoint runs/de_sft/checkpoints/last.ckpt "
        f"--shards data/default/maniskill/PickCube-v1/episodes/train --out {cache}`" in str(e.value)
    )
    assert "motvla fit --config stages/de_sft.yaml" in str(e.value)  # what makes the checkpoint it needs
    default = tmp_path / "data" / "default" / "maniskill" / "PickCube-v1" / "episodes" / "train"
    with pytest.raises(
        FileNotFoundError, match=re.escape(f"`motvla data default --out {tmp_path}/data/default`")
    ):
        EpisodeDataModule(str(default)).setup()
    # data.val of stage 2 (read at setup or when its loader is made)
    train = _episodes(tmp_path / "eps", env_id="PickCube-v1", split="train")
    val = tmp_path / "demos" / "PickCube-v1" / "episodes" / "val"
    dm = EpisodeDataModule(
        str(train), str(val), obs_horizon=2, action_horizon=4, use_rgb=False, num_workers=0
    )
    with pytest.raises(
        FileNotFoundError,
        match=re.escape(f"`motvla data maniskill --env PickCube-v1 --episodes 100 --out {tmp_path}/demos`"),
    ):
        dm.setup()
        dm.val_dataloader()


def test_missing_stage_1_inputs_name_the_command_that_makes_them(tmp_path):
    robot = tmp_path / "data" / "maniskill" / "StackCube-v1" / "vqa" / "train"
    dm = VQADataModule(train=[Source(str(robot))], state_dim=25, num_workers=0)
    with pytest.raises(
        FileNotFoundError,
        match=re.escape(f"{robot} not found")
        + ".*"
        + re.escape(
            f"`motvla data maniskill --env StackCube-v1 --episodes 100 --out {tmp_path}/data/maniskill`"
        ),
    ):
        dm.state_stats()
    shapes = tmp_path / "data" / "default" / "shapes" / "val"
    with pytest.raises(
        FileNotFoundError, match=re.escape(f"`motvla data default --out {tmp_path}/data/default`")
    ):
        shard_urls(str(shapes))
    with pytest.raises(
        FileNotFoundError, match=r"`motvla data procedural`, `llava`, `maniskill` or `default`"
    ):
        shard_urls(str(tmp_path / "elsewhere"))


def test_episodes_without_a_feature_cache_name_the_cache_command(tmp_path):
    """``hde: cache`` over plain episodes names the whole cache-features line, from these episodes."""
    from motvla.train.ae_dp import ActionExpertDP

    train = _episodes(tmp_path / "eps", env_id="PickCube-v1", split="train")
    dm = EpisodeDataModule(str(train), obs_horizon=2, action_horizon=4, use_hde=True, num_workers=0)
    module = ActionExpertDP(hde="cache", backbone_ckpt="runs/de_sft/checkpoints/last.ckpt", total_steps=2)
    with pytest.raises(ValueError) as e:
        make_trainer(tmp_path, 1, num_sanity_val_steps=0).fit(module, datamodule=dm)
    assert (
        "`motvla data cache-features --checkpoint runs/de_sft/checkpoints/last.ckpt --shards "
        f"{train} --out runs/features/PickCube-v1/train`" in str(e.value)
    )


# ---------------------------------------------------------------------------------------------- bf16 on CPU


def test_bf16_on_a_cpu_without_native_bf16_trains_in_fp32(monkeypatch):
    """An AVX2-only CPU runs bf16 matmuls ~50x slower than fp32 (measured on this session's AMD EPYC), which
    made the demo's stage 1 take over an hour instead of minutes; such a run switches to 32-true, saying so."""
    import motvla.cli.config_checks as cc

    monkeypatch.setattr(cc, "native_bf16", lambda: False)
    assert cc.cpu_precision({"precision": "bf16-mixed", "accelerator": "cpu"}) == "32-true"
    assert cc.cpu_precision({"precision": "bf16-mixed", "accelerator": "gpu"}) is None
    assert cc.cpu_precision({"precision": "32-true", "accelerator": "cpu"}) is None
    monkeypatch.setattr(cc, "native_bf16", lambda: True)  # a CPU with AVX512-BF16 / AMX
    assert cc.cpu_precision({"precision": "bf16-mixed", "accelerator": "cpu"}) is None
    monkeypatch.setattr(cc, "native_bf16", lambda: None)  # flags unreadable: nothing changes
    assert cc.cpu_precision({"precision": "bf16-mixed", "accelerator": "cpu"}) is None


def test_the_fit_command_switches_a_slow_bf16_run_to_fp32(tmp_path, monkeypatch):
    import motvla.cli.config_checks as cc

    monkeypatch.setattr(cc, "native_bf16", lambda: False)
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "boring.yaml"
    cfg.write_text(BORING.replace("accelerator: cpu", "accelerator: cpu\n  precision: bf16-mixed"))
    with pytest.warns(UserWarning, match=r"precision=bf16-mixed .*not have natively.*training in 32-true"):
        main(["fit", "--config", str(cfg)])
    assert "precision: 32-true" in (tmp_path / "run" / "config.yaml").read_text()  # what the run used
    monkeypatch.setenv("MOTVLA_KEEP_PRECISION", "1")
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        main(["fit", "--config", str(cfg)])
    assert not [w for w in caught if "32-true" in str(w.message)]
