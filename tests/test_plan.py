"""`motvla plan`: per-GPU memory per strategy from a stage file (the measured check is in test_distributed)."""

import json
from pathlib import Path

import pytest
import yaml

from motvla.cli import main
from motvla.train.plan import GiB, count_stage1, load_stage, parse_bytes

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


def test_the_14b_stage_files_plan_with_the_preset_of_their_weights(capsys):
    """stages/de_sft_14b.yaml names a local BAGEL directory; --preset 7b plans it before the weights are there,
    with the same figures as the 7b preset given in a config."""
    main(
        [
            "plan",
            "--config",
            str(ROOT / "stages" / "de_sft_14b.yaml"),
            "--preset",
            "7b",
            "--gpus",
            "8",
            "--json",
        ]
    )
    fourteen = json.loads(capsys.readouterr().out)
    assert fourteen["deepspeed_zero3"]["total"] < 0.9 * 80 * GiB < fourteen["ddp"]["total"]
    with pytest.raises(SystemExit) as e:  # no weights and no preset: says how to plan
        main(["plan", "--config", str(ROOT / "stages" / "de_sft_14b.yaml"), "--gpus", "8"])
    assert e.value.code == 2 and "--preset 7b" in capsys.readouterr().err


def test_stage_2_plan_counts_the_action_expert_the_stage_builds(capsys):
    """Stage 2 from a feature cache: the trainable parameters are those of the action expert the stage builds
    (sizes from the data, h^DE's width from the 7b backbone), no backbone weights, and activations measured on
    the meta device that grow with the batch."""
    import torch

    from motvla.model.action_expert import ActionExpert, ActionExpertConfig
    from motvla.train.plan import STAGE2_DATA_DEFAULTS, count_stage2, stage2_backbone

    cfg = load_stage([str(ROOT / "stages" / "ae_dp_14b.yaml")])  # batch_size 64
    main(
        [
            "plan",
            "--config",
            str(ROOT / "stages" / "ae_dp_14b.yaml"),
            "--preset",
            "7b",
            "--gpus",
            "8",
            "--json",
        ]
    )
    out = {64: json.loads(capsys.readouterr().out)}
    args = cfg["model"]["init_args"]
    m32, _ = count_stage2(args, cfg["data"]["init_args"], stage2_backbone(args, "7b"), 32)
    expert = dict(cfg["model"]["init_args"]["expert"])
    with torch.device("meta"):
        built = ActionExpert(ActionExpertConfig(
            **{k: v for k, v in STAGE2_DATA_DEFAULTS.items()}, hde_dim=3584, num_queries=16, **expert
        ))  # fmt: skip
    n = sum(p.numel() for p in built.parameters())
    assert out[64]["ddp"]["params"] == 4 * n  # fp32 weights under bf16-mixed (autocast), the expert only
    assert out[64]["ddp"]["optimizer"] == 8 * n
    assert (
        1.8 * m32.measured_activations[0]
        <= out[64]["ddp"]["activations"]
        <= 2.2 * m32.measured_activations[0]
    )


def test_plan_names_what_it_cannot_plan(tmp_path, capsys, monkeypatch):
    # no runs/de_sft here, whatever the checkout holds (scripts/demo.sh writes one)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["plan", "--config", str(ROOT / "stages" / "ae_dp.yaml")])  # its stage-1 backbone is not there
    assert e.value.code == 2 and "--preset" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["plan", "--config", str(tmp_path / "nope.yaml")])
    assert "no config file" in capsys.readouterr().err


def test_plan_refuses_an_absurd_cluster_and_a_strategy_it_cannot_count(tmp_path, capsys):
    """#33: --gpus 1000000000000 planned as a cluster that fits, and a fragment's unknown strategy was ignored
    (the table then read as if for the strategy the user named)."""
    with pytest.raises(SystemExit) as e:
        main(["plan", "--config", STAGE1, "--gpus", "1000000000000"])
    assert e.value.code == 2 and "not a cluster a stage runs on" in capsys.readouterr().err
    frag = tmp_path / "odd.yaml"
    frag.write_text(yaml.safe_dump({"trainer": {"strategy": {"class_path": "my.pkg.MagicStrategy"}}}))
    with pytest.raises(SystemExit) as e:
        main(["plan", "--config", STAGE1, "--config", str(frag)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "my.pkg.MagicStrategy, which motvla plan cannot count" in err, err
    main(
        [
            "plan",
            "--config",
            STAGE1,
            "--config",
            str(ROOT / "configs" / "strategy" / "deepspeed_zero3_offload.yaml"),
        ]
    )
    out = capsys.readouterr().out
    assert (
        " *deepspeed_zero3_offload " in out
        and "* the strategy the configs name (deepspeed_zero3_offload)" in out
    )
