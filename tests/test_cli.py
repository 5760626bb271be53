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
