"""Stage 1 runs: ``motvla fit`` and its resume (from last, after a kill, at an epoch boundary), checkpoints that
are refused, ``motvla test`` / ``predict``, and the robot-state token learning what only the state shows (the robot
set is written once for this module)."""

import csv
import io
from contextlib import redirect_stdout

import numpy as np
import pytest
import torch
import yaml

from conftest import make_trainer
from helpers.stages import fit_cli, stage1_datamodule, stage1_yaml
from motvla.cli import main
from motvla.data import write_shards
from motvla.data.formats import VQA_FORMAT, VQASample
from motvla.inference.checkpoints import load_stage1
from motvla.train.checkpointing import AtomicCheckpointIO
from motvla.train.de_sft import DomainExpertSFT

STATE_DIM = 25  # the width stages/de_sft.yaml reads (the Panda's robot state)
STEPS = ("Grasp the cube.", "Lift the cube.")
TASK = "Your meta task is: pick up the cube."


def _state_sample(i, split):
    """A robot-like sample whose motion step is in the state only: the image is blank, state[0] decides."""
    rng = np.random.default_rng(i + (100_000 if split == "val" else 0))
    state = rng.uniform(-1, 1, STATE_DIM).astype(np.float32)
    return VQASample(
        key=f"robot-{split}-{i:06d}",
        prompt=TASK,
        answer=STEPS[int(state[0] > 0)],
        source="robot",
        mode="fast",
        images=[np.full((32, 32, 3), 128, np.uint8)],
        state=state,
    )


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    d = tmp_path_factory.mktemp("robot")
    stats = {"min": [-1.0] * STATE_DIM, "max": [1.0] * STATE_DIM}
    for split, n in (("train", 256), ("val", 64)):
        write_shards(
            d / split,
            lambda i, split=split: _state_sample(i, split),
            n,
            fmt=VQA_FORMAT,
            samples_per_shard=64,
            progress=False,
            extra={"state_stats": stats},
        )
    return d


def test_cli_fit_then_resume_from_last(shapes, robot, tmp_path):
    fit_cli(tmp_path, shapes, 2, robot=robot)  # the shipped YAML, state token included
    last = tmp_path / "ckpt" / "last.ckpt"
    ck = torch.load(last, weights_only=False)
    assert ck["global_step"] == 2
    assert ck["motvla"]["stage"] == "de_sft" and ck["motvla"]["base_hash"]
    assert ck["motvla"]["config"]["state_dim"] == STATE_DIM
    # only what trained, and the state token's scaling (data statistics, not parameters)
    scaling = {"model.state_encoder.lo", "model.state_encoder.scale", "model.state_encoder.has_stats"}
    assert set(ck["state_dict"]) == {f"model.{n}" for n in ck["motvla"]["trainable"]} | scaling
    assert any(n.startswith("state_encoder.") for n in ck["motvla"]["trainable"])
    fit_cli(tmp_path, shapes, 4, "--ckpt_path=last", robot=robot)
    ck = torch.load(last, weights_only=False)
    assert ck["global_step"] == 4


def test_corrupt_or_foreign_checkpoint_is_refused(shapes, tmp_path, capsys):
    fit_cli(tmp_path, shapes, 2)
    last = tmp_path / "ckpt" / "last.ckpt"
    # The same arguments over another base (changed weights on disk, here its recorded fingerprint); other
    # arguments are refused before this check (tests/test_hardening.py).
    ck = torch.load(last, weights_only=True)
    ck["motvla"]["base_hash"] = "0" * 64
    torch.save(ck, tmp_path / "foreign.ckpt")
    module = DomainExpertSFT(**{k: v for k, v in ck["hyper_parameters"].items() if not k.startswith("_")})
    with pytest.raises(ValueError, match="trained on another frozen base"):
        make_trainer(tmp_path, 4, enable_checkpointing=False).fit(
            module, datamodule=stage1_datamodule(shapes, state_dim=0), ckpt_path=tmp_path / "foreign.ckpt"
        )
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(last.read_bytes()[:1000])
    with pytest.raises(SystemExit) as e:  # named from the file, before LightningCLI reads it
        fit_cli(tmp_path, shapes, 4, f"--ckpt_path={bad}")
    assert e.value.code == 2
    assert (
        f"motvla fit: error: cannot read the checkpoint {bad}: it is not a torch checkpoint"
        in capsys.readouterr().err
    )


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_final_step(shapes, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    cfg = stage1_yaml(tmp_path, shapes, 40)  # (state_dim 0: the paper's image-only expert)
    # Checkpoint every 2 steps; 32 samples per epoch = 4 steps, so the kill lands mid-epoch.
    proc = subprocess.Popen(
        [sys.executable, "-m", "motvla.cli", "fit", "--config", str(cfg)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    target = tmp_path / "ckpt" / "step000006.ckpt"
    deadline = time.time() + 240
    while not target.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert target.exists(), "the run never reached step 6"
    killed_at = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)["global_step"]
    # Lightning writes the step file before it refreshes last.ckpt, so a kill between the two leaves
    # last.ckpt one save behind (step 4), whole: each file is written atomically.
    assert 4 <= killed_at < 40
    main(["fit", "--config", str(cfg), "--ckpt_path=last"])
    assert torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)["global_step"] == 40
    # The resumed run continued rather than restarted: its first logged step is past the kill.
    resumed = sorted((tmp_path / "lightning_logs").glob("version_*"))[-1] / "metrics.csv"
    steps = [int(row["step"]) for row in csv.DictReader(resumed.open()) if row["step"]]
    assert min(steps) >= killed_at, (killed_at, min(steps))


def _robot_dm(robot, state_dim=STATE_DIM, **kw):
    kw = {"batch_size": 16, "val_batch_size": 64, "samples_per_epoch": 256, **kw}
    return stage1_datamodule(robot, "robot", state_dim=state_dim, **kw)


def _exact_match(module):
    recs = [r for r in module.val_records if r["source"] == "robot"]
    assert len(recs) == 64
    return sum(r["correct"] == r["total"] for r in recs) / len(recs)


def test_state_token_reads_the_motion_step_from_the_robot_state(robot, tmp_path):
    """The step is in the state only (blank images): the state token learns it, the image-only expert
    cannot; the checkpoint restores the state scaling, and the restored backbone reasons from a state."""
    scores = {}
    for state_dim in (STATE_DIM, 0):
        torch.manual_seed(0)
        module = DomainExpertSFT(lr=3e-3, warmup_steps=5, model_overrides={"state_dim": state_dim})
        trainer = make_trainer(
            tmp_path / str(state_dim), 60, limit_val_batches=1, plugins=[AtomicCheckpointIO()]
        )
        trainer.fit(module, datamodule=_robot_dm(robot, state_dim, samples_per_epoch=60 * 16))
        scores[state_dim] = _exact_match(module)
        if state_dim:
            groups = module.model.parameter_groups()
            assert set(module.trainable_names) == {*groups["expert"], *groups["queries"], *groups["state"]}
            assert groups["state"]
    # The step is state[0] > 0 (two equally likely answers) and the images are blank, so an expert without the
    # state guesses: exact match ~0.5, and 0.65 is 2.4 standard deviations above that on 64 samples. 0.85 is
    # far outside guessing: the state token read the rule. (Measured, 60 steps each: 0.94 and 0.41; 120 steps gave
    # the same, 0.94 and 0.41.)
    assert scores[STATE_DIM] >= 0.85 and scores[0] <= 0.65, scores
    ckpt = next((tmp_path / str(STATE_DIM)).rglob("*.ckpt"))
    model, meta = load_stage1(ckpt)
    assert meta["config"]["state_dim"] == STATE_DIM
    assert bool(model.state_encoder.has_stats) and torch.equal(
        model.state_encoder.lo, torch.full((STATE_DIM,), -1.0)
    )
    img = np.full((32, 32, 3), 128, np.uint8)
    states = np.stack([_state_sample(i, "val").state for i in range(8)])
    out = model.fast_reason([TASK] * 8, [img] * 8, state=states)
    want = [_state_sample(i, "val").answer for i in range(8)]
    assert sum(a.strip() == b for a, b in zip(out.text, want, strict=True)) >= 7, (out.text, want)
    # the same from the command line: `motvla reason` takes the stage-1 checkpoint, a frame and a state
    from PIL import Image

    Image.fromarray(img).save(tmp_path / "frame.png")
    said = []
    for i in range(8):
        buf = io.StringIO()
        state = ",".join(f"{x:.6f}" for x in states[i])
        with redirect_stdout(buf):
            main(
                [
                    "reason",
                    TASK,
                    f"--checkpoint={ckpt}",
                    f"--image={tmp_path / 'frame.png'}",
                    f"--state={state}",
                ]
            )
        said.append(buf.getvalue().strip())
    assert said == [t.strip() for t in out.text]


def test_state_token_settings_must_agree_with_the_data(robot, shapes, tmp_path):
    module = DomainExpertSFT(model_overrides={"state_dim": STATE_DIM})
    with pytest.raises(ValueError, match=r"data\.state_dim=0"):
        make_trainer(tmp_path, 1, enable_checkpointing=False).fit(module, datamodule=_robot_dm(robot, 0))
    module = DomainExpertSFT(model_overrides={"state_dim": STATE_DIM})
    with pytest.raises(ValueError, match="no training source records robot state statistics"):
        make_trainer(tmp_path, 1, enable_checkpointing=False).fit(
            module, datamodule=stage1_datamodule(shapes, state_dim=STATE_DIM)
        )


def test_cli_test_and_predict_on_the_held_out_split(shapes, robot, tmp_path, capsys):
    """`motvla test` scores the held-out sources with the reasoning metrics; `motvla predict` writes fast and
    slow reasoning per held-out sample as JSONL."""
    import json

    fit_cli(tmp_path, shapes, 2, robot=robot)
    cfg = stage1_yaml(tmp_path, shapes, 2, robot)
    capsys.readouterr()
    main(["test", "--config", str(cfg), "--ckpt_path", str(tmp_path / "ckpt" / "last.ckpt")])
    out = capsys.readouterr().out
    assert "reasoning metrics on the held-out split" in out and "robot" in out
    header = {c for f in tmp_path.rglob("metrics.csv") for c in f.read_text().splitlines()[0].split(",")}
    assert {"test/loss", "test/robot/token_acc", "test/robot/bleu4", "test/shapes/cider"} <= header
    main(["predict", "--config", str(cfg), "--ckpt_path", str(tmp_path / "ckpt" / "last.ckpt")])
    lines = (tmp_path / "predictions.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    assert len(recs) == 32 + 64  # every held-out sample of both sources, once
    assert {r["source"] for r in recs} == {"shapes", "robot"}
    assert all(isinstance(r["fast"], str) and isinstance(r["slow"], str) and r["prompt"] for r in recs)
    assert len({r["key"] for r in recs}) == len(recs)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_a_run_resumed_at_an_epoch_boundary_trains_on_what_a_straight_run_reads(
    shapes, tmp_path, num_workers
):
    """4 steps of 2 epochs straight, and 2 steps then `--ckpt_path last` to 4: the same weights exactly. The data
    streams are keyed by the trainer's epoch (restored on resume), not by how many epochs the process has run,
    so the resumed run reads epoch 1's samples (measured before: it re-read epoch 0's, 1e-4 off after 4 steps)."""
    ends = {}
    for name in ("straight", "cut"):
        d = tmp_path / name
        d.mkdir()
        cfg = stage1_yaml(d, shapes, 4)
        c = yaml.safe_load(cfg.read_text())
        c["data"]["init_args"].update(samples_per_epoch=16, batch_size=8, num_workers=num_workers)
        cfg.write_text(yaml.safe_dump(c))
        if name == "cut":
            main(["fit", "--config", str(cfg), "--trainer.max_steps=2"])
            main(["fit", "--config", str(cfg), "--ckpt_path=last"])
        else:
            main(["fit", "--config", str(cfg)])
        ends[name] = torch.load(d / "ckpt" / "last.ckpt", weights_only=True)
    a, b = ends["straight"], ends["cut"]
    assert a["global_step"] == b["global_step"] == 4 and a["epoch"] == b["epoch"]
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k, v in a["state_dict"].items():
        assert torch.equal(b["state_dict"][k], v), k
