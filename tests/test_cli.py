"""The motvla command: LightningCLI subcommands with omegaconf parsing, and the demo."""

import subprocess
import sys

import pytest

from motvla.cli import main

BORING = """
seed_everything: 0
model:
  class_path: lightning.pytorch.demos.boring_classes.BoringModel
data:
  class_path: lightning.pytorch.demos.boring_classes.BoringDataModule
trainer:
  accelerator: cpu
  max_steps: 2
  limit_val_batches: 1
  logger: false
  enable_checkpointing: false
  enable_progress_bar: false
  default_root_dir: ${oc.env:MOTVLA_TEST_ROOT}
"""


def test_fit_runs_through_lightning_cli_with_omegaconf(tmp_path, monkeypatch):
    monkeypatch.setenv("MOTVLA_TEST_ROOT", str(tmp_path / "run"))
    cfg = tmp_path / "boring.yaml"
    cfg.write_text(BORING)
    main(["fit", "--config", str(cfg)])
    saved = (tmp_path / "run" / "config.yaml").read_text()
    # the interpolation was resolved by the omegaconf parser mode
    assert str(tmp_path / "run") in saved and "max_steps: 2" in saved


def test_malformed_config_is_reported(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MOTVLA_TEST_ROOT", str(tmp_path / "run"))
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(BORING.replace("max_steps: 2", "max_stepz: 2"))
    with pytest.raises(SystemExit) as e:
        main(["fit", "--config", str(cfg)])
    assert e.value.code != 0
    assert "max_stepz" in capsys.readouterr().err


def test_unresolvable_interpolation_is_reported(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("MOTVLA_TEST_ROOT", raising=False)
    cfg = tmp_path / "interp.yaml"
    cfg.write_text(BORING)
    with pytest.raises(SystemExit) as e:
        main(["fit", "--config", str(cfg)])
    assert e.value.code == 2
    assert "MOTVLA_TEST_ROOT" in capsys.readouterr().err


def test_demo_runs_from_the_console_script():
    out = subprocess.run(
        [sys.executable, "-m", "motvla.cli", "demo", "--max-new-tokens", "4"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "[fast reasoning]" in out.stdout and "h^DE (1, 16, 64)" in out.stdout
    assert "4 tokens autoregressively" in out.stdout


def test_unknown_subcommand_fails():
    with pytest.raises(SystemExit):
        main(["frobnicate"])


def test_help_answers_without_torch():
    code = (
        "import sys\nfrom motvla.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('torch' in sys.modules, 'lightning' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "evaluate" in out.stdout and out.stdout.strip().splitlines()[-1] == "False False"


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["reason", "hi", "--mode", "medium"], 'motvla reason: error: Parser key "mode"'),
        (["data", "stats", "/no/such/dir"], "motvla data stats: error: /no/such/dir/manifest.json not found"),
        (["evaluate", "/no/such.ckpt"], "motvla evaluate: error: no stage-2 checkpoint at /no/such.ckpt"),
        (["reason", "hi", "--checkpoint", "/no/such/dir"], "motvla reason: error: no model directory"),
        (["frobnicate"], "motvla frobnicate: error: argument command: invalid choice"),
        (["reason", "hi", "--image", "/no/such.png"], "motvla reason: error: no image file at /no/such.png"),
        (["reason", "hi", "--image", __file__], f"motvla reason: error: {__file__} is not an image file"),
    ],
)
def test_known_errors_are_one_line_and_exit_2(argv, said, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(said) and "\n" not in err and "Traceback" not in err


def test_a_corrupt_checkpoint_is_named_from_the_file(tmp_path, capsys):
    """The file is looked at (a zip archive whose members pass their CRC), not the text of a torch exception."""
    import torch

    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"w": torch.arange(1000.0)}}, good)
    data = bytearray(good.read_bytes())
    bad = tmp_path / "flipped.ckpt"
    i = data.find(b"\x00\x00\x80\x3f")  # inside the tensor bytes (1.0 as float32)
    data[i + 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(good.read_bytes()[: len(data) // 2])
    for path, why in ((bad, "fails its CRC check"), (truncated, "not a torch checkpoint archive")):
        with pytest.raises(SystemExit) as e:
            main(["reason", "hi", "--checkpoint", str(path)])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert f"motvla reason: error: cannot read the checkpoint {path}" in err and why in err
        with pytest.raises(SystemExit) as e:
            main(["validate", "--config", str(tmp_path / "unused.yaml"), "--ckpt_path", str(path)])
        assert e.value.code == 2 and why in capsys.readouterr().err


def test_commands_take_a_config_and_print_theirs(tmp_path, capsys):
    import yaml

    with pytest.raises(SystemExit) as e:
        main(["evaluate", "x.ckpt", "--episodes", "7", "--seed-start", "2000000", "--env", "PickCube-v1", "StackCube-v1",
              "--print_config"])  # fmt: skip
    assert e.value.code in (0, None)
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert (
        cfg["episodes"] == 7
        and cfg["seed_start"] == 2000000
        and cfg["env"] == ["PickCube-v1", "StackCube-v1"]
    )
    assert cfg["videos"] == 0 and "max_steps" in cfg  # every argument, defaults included
    (tmp_path / "ev.yaml").write_text(yaml.safe_dump({**cfg, "episodes": 3}))
    with pytest.raises(SystemExit):
        main(["evaluate", "--config", str(tmp_path / "ev.yaml"), "--print_config"])
    assert yaml.safe_load(capsys.readouterr().out)["episodes"] == 3


def test_a_failing_command_leaves_autograd_on():
    import torch

    with pytest.raises(SystemExit):
        main(["evaluate", "/no/such.ckpt"])
    assert torch.is_grad_enabled()


def test_evaluation_chunks_cover_the_seeds_in_order():
    from motvla.sim.parallel import chunks

    seeds = list(range(1_000_000, 1_000_103))
    for workers in (1, 2, 3, 8):
        parts = chunks(seeds, workers)
        assert [s for p in parts for s in p] == seeds
        assert len(parts) <= 4 * workers and len({len(p) for p in parts[:-1]}) <= 1  # equal but the last
    assert chunks(seeds[:3], 8) == [[1_000_000], [1_000_001], [1_000_002]]


def test_evaluation_results_carry_wilson_intervals():
    from motvla.sim.intervals import wilson
    from motvla.sim.rollout import format_results, summarize

    eps = [{"seed": i, "success_once": i < 3, "success_at_end": i < 1, "steps": 10, "clipped_steps": 0,
            "error": None} for i in range(10)]  # fmt: skip
    r = summarize("PickCube-v1", eps, 1.0, [])
    assert r["success_once"] == 0.3 and r["success_once_ci95"] == wilson(3, 10)
    assert r["success_at_end_ci95"] == wilson(1, 10) and r["env_steps"] == 100
    lo, hi = wilson(3, 10)
    assert f"0.30 [{lo:.2f}, {hi:.2f}]" in format_results([r])


@pytest.mark.parametrize(("flag", "value"), [("--episodes", "-3"), ("--episodes", "0"), ("--videos", "-1")])
def test_evaluate_refuses_a_count_that_runs_nothing(flag, value, tmp_path, capsys):
    """#33: `evaluate --episodes -3` evaluated nothing and exited 0, as if it had passed."""
    with pytest.raises(SystemExit) as e:
        main(["evaluate", str(tmp_path / "x.ckpt"), flag, value])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"{flag} must be >=" in err, err
