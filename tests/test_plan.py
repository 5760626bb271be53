"""`motvla plan`: per-GPU memory per strategy from a stage file (the measured check is in test_distributed)."""

import json
from pathlib import Path

import pytest
import yaml

from motvla.cli import main
from motvla.plan import GiB, count_stage1, load_stage, parse_bytes

ROOT = Path(__file__).parents[1]
STAGE1 = str(ROOT / "stages" / "de_sft.yaml")


def test_sizes_parse():
    assert parse_bytes("80GB") == 80 * GiB == parse_bytes("80GiB") == parse_bytes("80g")
    assert parse_bytes("24000MB") == 24000 * 1024**2
    with pytest.raises(ValueError, match="80GB"):
        parse_bytes("eighty")


def _preset(tmp_path, name="7b"):
    p = tmp_path / f"{name}.yaml"
    p.write_text(
        yaml.safe_dump({"model": {"init_args": {"preset": name}}, "data": {"init_args": {"batch_size": 4}}})
    )
    return p


def test_the_14b_stage_1_on_8_and_on_1_h100(tmp_path, capsys):
    """The 7b preset (the paper's MoTVLA-14B): ~14.6B parameters with the vision tower, the expert trainable."""
    main(["plan", "--config", STAGE1, "--config", str(_preset(tmp_path)), "--gpus", "8", "--json"])
    eight = json.loads(capsys.readouterr().out)
    assert set(eight) == {"ddp", "deepspeed_zero2", "deepspeed_zero3", "deepspeed_zero3_offload", "fsdp2"}
    assert all(set(v) == {"params", "grads", "optimizer", "activations", "total"} for v in eight.values())
    assert eight["ddp"]["total"] > 80 * GiB  # whole weights + AdamW on every GPU
    assert eight["deepspeed_zero3"]["total"] < 0.9 * 80 * GiB
    # the frozen generalist is weights only: AdamW's 8 bytes per trainable (expert) parameter, not per parameter
    m = count_stage1(load_stage([STAGE1, str(_preset(tmp_path))])["model"]["init_args"])
    assert m.trainable < m.total / 2
    assert eight["ddp"]["optimizer"] == 8 * m.trainable
    main(["plan", "--config", STAGE1, "--config", str(_preset(tmp_path)), "--gpus", "1"])
    out = capsys.readouterr().out
    assert "14.5" in out or "14.6" in out
    rows = {line.split()[0]: line for line in out.splitlines()[2:]}
    assert "does not fit" in rows["deepspeed_zero3"] and "does not fit" in rows["fsdp2"]
    assert "CPU memory" in rows["deepspeed_zero3_offload"]


def test_plan_names_what_it_cannot_plan(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["plan", "--config", str(ROOT / "stages" / "ae_dp.yaml")])
    assert e.value.code == 2 and "covers stage 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["plan", "--config", str(tmp_path / "nope.yaml")])
    assert "no config file" in capsys.readouterr().err
