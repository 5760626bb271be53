"""Issue #14: opening a checkpoint runs nothing (item 1); resuming is honest about the config (item 4); model and
data agree on every shared size (item 5)."""

import os
import shutil

import pytest
import torch
import yaml

from helpers.stages import (
    TINY_EXPERT,
    fit_cli,
    stage1_datamodule,
    stage1_yaml,
    stage2_datamodule,
    stage2_trainer,
    stage2_yaml,
)
from motvla.cli import main
from motvla.inference.checkpoints import UnsafeCheckpointError, load_stage1, read_checkpoint


class _Payload:
    """What a crafted checkpoint carries: unpickling it runs ``os.system`` (creating ``marker``)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(real: str | os.PathLike, out, marker):
    """A real checkpoint with one more entry whose unpickling runs code: it passes every file-level check."""
    ck = torch.load(real, weights_only=False)
    ck["hyper_parameters"]["note"] = _Payload(marker)
    torch.save(ck, out)
    return out


def test_the_crafted_file_runs_code_when_unpickled_unsafely(stage1, tmp_path):
    """The control: without weights_only the payload does run, so the tests below could fail."""
    marker = tmp_path / "ran"
    torch.load(_crafted(stage1, tmp_path / "evil.ckpt", marker), weights_only=False)
    assert marker.exists()


def test_no_load_path_runs_a_crafted_checkpoint(stage1, data, tmp_path, capsys):
    from motvla.inference.policy import Policy
    from motvla.train.ae_dp import ActionExpertDP

    marker = tmp_path / "ran"
    evil = _crafted(stage1, tmp_path / "evil.ckpt", marker)
    with pytest.raises(
        UnsafeCheckpointError, match=r"refused to load .*tests\.test_hardening|refused to load"
    ):
        read_checkpoint(evil)
    with pytest.raises(UnsafeCheckpointError):  # motvla reason --checkpoint, the feature cache, stage 2
        load_stage1(evil)
    with pytest.raises(UnsafeCheckpointError):  # motvla evaluate
        Policy.from_checkpoint(evil)
    module = ActionExpertDP(backbone_ckpt=str(evil), hde="online", total_steps=2)
    with pytest.raises(UnsafeCheckpointError):  # stage 2's backbone
        stage2_trainer(tmp_path, 1).fit(module, datamodule=stage2_datamodule(data / "train"))
    for argv in (
        ["reason", "Pick up the cube.", "--checkpoint", str(evil)],
        [
            "data",
            "cache-features",
            "--checkpoint",
            str(evil),
            "--shards",
            str(data / "train"),
            "--out",
            str(tmp_path / "c"),
        ],
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert "refused to load" in capsys.readouterr().err
    assert not marker.exists()


def test_resume_never_runs_a_crafted_checkpoint(shapes, tmp_path, capsys):
    fit_cli(tmp_path, shapes, 2)
    marker = tmp_path / "ran"
    last = tmp_path / "ckpt" / "last.ckpt"
    evil = _crafted(last, tmp_path / "evil.ckpt", marker)
    with pytest.raises(SystemExit) as e:  # --ckpt_path FILE
        fit_cli(tmp_path, shapes, 4, f"--ckpt_path={evil}")
    assert e.value.code == 2 and "refused to load" in capsys.readouterr().err
    shutil.copy(evil, last)
    with pytest.raises(SystemExit) as e:  # --ckpt_path last
        fit_cli(tmp_path, shapes, 4, "--ckpt_path=last")
    assert e.value.code == 2 and "refused to load" in capsys.readouterr().err
    assert not marker.exists()


# ----------------------------------------------------------------- #33 item 1: crafted sharded checkpoint dirs


def _zero_dir(real, out, marker=None, payload_in=None, tag="checkpoint"):
    """A DeepSpeed ZeRO-2 directory (one process) holding the stage-1 checkpoint ``real``: the files and keys
    DeepSpeed 0.19 writes (``latest``, model states with ``param_shapes``, the fp32 partition in the optimizer
    states). With ``payload_in`` ("states" / "optim") that file carries a payload that runs when unpickled."""
    ck = torch.load(real, weights_only=False)  # ours, trusted
    sd = ck.pop("state_dict")
    states = {
        **ck, "module": {}, "buffer_names": [], "shared_params": {}, "frozen_param_shapes": None,
        "param_shapes": [{f"_forward_module.{k}": v.shape for k, v in sd.items()}],
        "dp_world_size": 1, "ds_version": "0.19.8",
    }  # fmt: skip
    flat = torch.cat([v.float().reshape(-1) for v in sd.values()])
    optim = {"optimizer_state_dict": {"zero_stage": 2, "partition_count": 1,
                                      "single_partition_of_fp32_groups": [flat]}}  # fmt: skip
    if payload_in == "states":
        states["note"] = _Payload(marker)
    elif payload_in == "optim":
        optim["note"] = _Payload(marker)
    d = out / tag
    d.mkdir(parents=True)
    torch.save(states, d / "mp_rank_00_model_states.pt")
    torch.save(optim, d / "zero_pp_rank_0_mp_rank_00_optim_states.pt")
    return sd


def _zero_tag_escape(real, out, marker):
    """``latest`` names ``sub/checkpoint`` (clean: what the check reads); ``checkpoint`` beside it carries the
    payload (what a loader given the tag's last component reads)."""
    _zero_dir(real, out, tag="sub/checkpoint")
    _zero_dir(real, out, marker, "states")
    (out / "latest").write_text("sub/checkpoint")
    return out


def _dcp_dir(real, out, marker=None, payload_under=None):
    """A torch distributed checkpoint as FSDP2's strategy writes it (``.metadata``, ``*.distcp``, ``meta.pt``)
    holding the stage-1 checkpoint ``real``; with ``payload_under`` ("state_dict" / "optimizer_0") a pickled entry
    there carries a payload."""
    import torch.distributed.checkpoint as dcp

    ck = torch.load(real, weights_only=False)  # ours, trusted
    state = {"state_dict": dict(ck.pop("state_dict"))}
    if payload_under:
        state.setdefault(payload_under, {})["note"] = _Payload(marker)
    out.mkdir(parents=True)
    dcp.save(state, checkpoint_id=out, no_dist=True)
    torch.save(ck, out / "meta.pt")
    return out


def test_the_crafted_sharded_layouts_run_code_when_read_as_torch_and_deepspeed_read_them(stage1, tmp_path):
    """The controls: DeepSpeed's converter, torch's distributed-checkpoint reader and Lightning's resume reader
    each run the payload of one layout below, so the refusals that follow could fail."""
    import contextlib
    import io
    import warnings

    from deepspeed.utils.zero_to_fp32 import get_fp32_state_dict_from_zero_checkpoint
    from lightning.fabric.strategies.fsdp import _distributed_checkpoint_load
    from torch.distributed.checkpoint.state_dict_loader import _load_state_dict_from_keys

    for k, read in enumerate((
        lambda m: get_fp32_state_dict_from_zero_checkpoint(str(_zero_tag_escape(stage1, tmp_path / "a", m)),
                                                           tag="checkpoint"),
        lambda m: _load_state_dict_from_keys({"state_dict"}, checkpoint_id=_dcp_dir(stage1, tmp_path / "b", m,
                                                                                      "state_dict")),
        lambda m: _distributed_checkpoint_load({"optimizer_0": {"note": None}},
                                               _dcp_dir(stage1, tmp_path / "c", m, "optimizer_0")),
    )):  # fmt: skip
        marker = tmp_path / f"ran{k}"
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with contextlib.suppress(Exception):  # what matters is that the payload ran while reading
                read(marker)
        assert marker.exists(), k


def test_no_load_path_runs_a_crafted_sharded_checkpoint(stage1, tmp_path, monkeypatch, capsys):
    """Every reader of a checkpoint directory (read_checkpoint under reason, chat, export, the feature cache,
    stage 2's backbone and a stage-2 checkpoint's recorded backbone; the strategies' resume) refuses each crafted
    layout and runs nothing: a tag leading elsewhere, a pickled entry under a DCP model state, a pickled entry of
    an optimizer state read at resume, and a file whose payload the file check did not see (a file replaced
    between the check and the load: the check is switched off, the load alone must hold)."""
    from motvla.inference.backbones import load_backbone

    marker = tmp_path / "ran"
    escape = _zero_tag_escape(stage1, tmp_path / "escape.ckpt", marker)
    dcp_model = _dcp_dir(stage1, tmp_path / "dcp_model.ckpt", marker, "state_dict")
    for d in (escape, dcp_model):
        with pytest.raises(UnsafeCheckpointError, match="refused to load"):
            read_checkpoint(d)
        with pytest.raises(UnsafeCheckpointError):  # reason --checkpoint, cache-features, stage 2's backbone
            load_stage1(d)
        with pytest.raises(
            UnsafeCheckpointError
        ):  # a stage-2 checkpoint's recorded backbone (evaluate, serve)
            load_backbone(str(d), None)
        with pytest.raises(SystemExit) as e:
            main(["reason", "Pick up the cube.", "--checkpoint", str(d)])
        assert e.value.code == 2 and "refused to load" in capsys.readouterr().err
    assert not marker.exists()
    from motvla.train.strategies import safe_distributed_checkpoint_load

    with pytest.raises(UnsafeCheckpointError, match=r"'optimizer_0\.note'"):  # FSDP2Strategy's resume reader
        safe_distributed_checkpoint_load(
            {"optimizer_0": {"note": None}}, _dcp_dir(stage1, tmp_path / "dcp_optim", marker, "optimizer_0")
        )
    late = tmp_path / "late"
    _zero_dir(stage1, late, marker, "optim")
    (late / "latest").write_text("checkpoint")
    monkeypatch.setattr(torch.serialization, "get_unsafe_globals_in_checkpoint", lambda f: [])
    with pytest.raises(UnsafeCheckpointError):
        read_checkpoint(late)
    from deepspeed.runtime.checkpoint_engine.torch_checkpoint_engine import TorchCheckpointEngine

    from motvla.train.strategies import SafeReads

    with pytest.raises(UnsafeCheckpointError):  # DeepSpeedStrategy's resume: the engine's reads
        SafeReads(TorchCheckpointEngine()).load(
            str(late / "checkpoint" / "zero_pp_rank_0_mp_rank_00_optim_states.pt")
        )
    assert not marker.exists()


def test_the_crafted_layouts_without_payload_load_as_the_checkpoint_file(stage1, tmp_path):
    """The layouts above are real checkpoints: without the payload each reads back the file's tensors exactly
    (so the refusals are of the payload, not of a layout motvla cannot read)."""
    want = read_checkpoint(stage1)["state_dict"]
    zero = tmp_path / "zero"
    _zero_dir(stage1, zero)
    (zero / "latest").write_text("checkpoint")
    for d in (zero, _dcp_dir(stage1, tmp_path / "dcp")):
        got = read_checkpoint(d)
        assert set(got["state_dict"]) == set(want)
        for k, v in want.items():
            assert torch.equal(got["state_dict"][k], v.float()), k
        assert got["motvla"]["stage"] == "de_sft"
    _, meta = load_stage1(zero)
    assert meta["trained_hash"] == load_stage1(stage1)[1]["trained_hash"]


# ------------------------------------------------------------------------------------------ item 4: resume


def test_resume_with_a_changed_model_argument_is_refused_with_the_list(shapes, tmp_path, capsys):
    fit_cli(tmp_path, shapes, 2)
    last = tmp_path / "ckpt" / "last.ckpt"
    before = last.read_bytes()
    for extra in (["--ckpt_path=last"], [f"--ckpt_path={last}"]):  # both ways of naming it
        with pytest.raises(SystemExit) as e:
            fit_cli(tmp_path, shapes, 4, *extra, "--model.lr=0.01", "--model.lora_rank=4")
        err = capsys.readouterr().err
        assert e.value.code == 2
        assert "2 differ" in err and "model.lr: 0.001 in the checkpoint, 0.01 now" in err, err
        assert "model.lora_rank: 0 in the checkpoint, 4 now" in err
        assert "another frozen base" not in err
    assert last.read_bytes() == before  # nothing was trained or written


def test_resume_keeps_the_command_lines_model_arguments(shapes, tmp_path):
    """LightningCLI would replace them with the checkpoint's; a changed free argument is applied instead."""
    fit_cli(tmp_path, shapes, 2)
    last = tmp_path / "ckpt" / "last.ckpt"
    with pytest.warns(UserWarning, match=r"applied: model\.max_val_records: 2000 in the checkpoint, 7 now"):
        fit_cli(tmp_path, shapes, 4, f"--ckpt_path={last}", "--model.max_val_records=7")
    ck = read_checkpoint(last)
    assert ck["global_step"] == 4
    assert ck["hyper_parameters"]["max_val_records"] == 7  # recorded as applied


def test_a_checkpoint_of_the_other_stage_is_named(shapes, data, stage1, tmp_path, capsys):
    fit_cli(tmp_path / "s1", shapes, 2) if (tmp_path / "s1").mkdir() is None else None
    s1 = tmp_path / "s1" / "ckpt" / "last.ckpt"
    (tmp_path / "s2").mkdir()
    with pytest.raises(SystemExit) as e:
        main(["fit", "--config", str(stage2_yaml(tmp_path / "s2", data, stage1, 4)), f"--ckpt_path={s1}"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert "this is a de_sft checkpoint" in err and "stages/ae_dp.yaml" in err, err


def test_resume_names_a_changed_schedule_length(shapes, tmp_path):
    cfg = stage1_yaml(tmp_path, shapes, 2)
    c = yaml.safe_load(cfg.read_text())
    c["model"]["init_args"]["total_steps"] = None  # the schedule follows trainer.max_steps
    cfg.write_text(yaml.safe_dump(c))
    main(["fit", "--config", str(cfg)])
    with pytest.warns(UserWarning, match=r"schedule was 2 steps long and is now 4"):
        main(["fit", "--config", str(cfg), "--trainer.max_steps=4", "--ckpt_path=last"])


# ------------------------------------------------------------------------------- item 5: sizes that must agree


def test_stage2_options_that_must_agree_with_the_data_name_both(data, stage1, tmp_path):
    from motvla.data.shards import update_manifest
    from motvla.train.ae_dp import ActionExpertDP

    for key, value, said in (
        ("image_size", 96, r"model\.expert\.image_size=96 but the episodes' frames .* gives 64"),
        ("num_queries", 8, r"model\.expert\.num_queries=8 but the stage-1 backbone's queries gives 16"),
        ("action_horizon", 8, r"model\.expert\.action_horizon=8 but data\.action_horizon gives 4"),
    ):
        module = ActionExpertDP(backbone_ckpt=str(stage1), expert={**TINY_EXPERT, key: value}, total_steps=2)
        with pytest.raises(ValueError, match=said):
            stage2_trainer(tmp_path, 1).fit(module, datamodule=stage2_datamodule(data / "train"))
    val = tmp_path / "val"
    shutil.copytree(data / "val", val)
    update_manifest(val, image_size=96)
    module = ActionExpertDP(backbone_ckpt=str(stage1), expert=TINY_EXPERT, total_steps=2)
    with pytest.raises(ValueError, match=r"data\.val .* has image_size 96 but data\.train .* has 64"):
        stage2_trainer(tmp_path, 1).fit(module, datamodule=stage2_datamodule(data / "train", val))


def test_stage1_options_that_must_agree_with_the_model_name_both(shapes, tmp_path):
    from motvla.train.de_sft import DomainExpertSFT

    for key, value in (("image_size", 48), ("num_image_tokens", 4), ("num_queries", 24)):
        module = DomainExpertSFT(model_overrides={"state_dim": 0}, total_steps=2)
        with pytest.raises(ValueError, match=rf"the model's {key} is \d+ but data\.{key}={value}"):
            stage2_trainer(tmp_path, 1).fit(module, datamodule=stage1_datamodule(shapes, **{key: value}))


# ------------------------------------------------------------------------------- item 2: SIGTERM


def test_sigterm_ends_a_run_after_saving_its_step(shapes, tmp_path):
    """Periodic checkpoints are off (every 10000 steps): the only checkpoint is the one SIGTERM writes."""
    import signal
    import subprocess
    import sys
    import time

    cfg = stage1_yaml(tmp_path, shapes, 100000)
    c = yaml.safe_load(cfg.read_text())
    c["trainer"]["callbacks"][0]["init_args"]["every_n_train_steps"] = 10000
    c["trainer"]["val_check_interval"] = 10000
    c["model"]["init_args"]["total_steps"] = 100000
    cfg.write_text(yaml.safe_dump(c))
    log = tmp_path / "stderr.log"
    with log.open("w") as out:
        p = subprocess.Popen([sys.executable, "-m", "motvla.cli", "fit", "--config", str(cfg)],
                             stdout=subprocess.DEVNULL, stderr=out, text=True, cwd=tmp_path)  # fmt: skip
    lock = tmp_path / "ckpt" / ".motvla.lock"  # taken when fitting starts
    # Lightning installs its SIGTERM handler just after the callbacks' setup, whose checkpoint callback warns about
    # its (locked, so non-empty) directory: waiting for that warning, not a fixed time after the lock, is what a
    # loaded machine needs (it showed exit -15, the signal before the handler, 5 s after the lock appeared)
    deadline = time.time() + 120
    while "exists and is not empty" not in log.read_text() and time.time() < deadline and p.poll() is None:
        time.sleep(0.5)
    assert lock.exists(), log.read_text()[-3000:]
    time.sleep(5)  # the handler installed, some training steps run
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=120)
    err = log.read_text()
    assert p.returncode == 143, err[-3000:]
    ck = read_checkpoint(tmp_path / "ckpt" / "last.ckpt")
    assert ck["global_step"] > 0
    assert f"SIGTERM: stopped after step {ck['global_step']}" in err
    assert not lock.exists()  # released on the way out


# ------------------------------------------------------------- #33 item 8: sizes from files checked before allocation


_HUGE_CONFIG = """
import json, sys
from pathlib import Path
from motvla import MoTVLA
from motvla.model.weights import CheckpointError

d = Path(sys.argv[1])
cfg = json.loads((d / "config.json").read_text())
cfg.update(hidden_size=16384, intermediate_size=65536)  # about 40 GB of fp32 parameters
(d / "config.json").write_text(json.dumps(cfg))
try:
    MoTVLA.from_pretrained(d)
except CheckpointError as e:
    print("REFUSED", str(e)[:200])
"""


def test_a_config_declaring_huge_widths_is_refused_before_anything_is_allocated(tmp_path):
    """A save_pretrained directory whose config.json declares widths of about 40 GB: the widths are compared with
    the weight files' headers first (on the meta device), so the load is refused by name within an address-space
    limit of 4 GB above the interpreter's own, where building the model first fails to allocate (or, without
    the limit, is killed for memory)."""
    import resource
    import subprocess
    import sys

    from motvla import MoTVLA

    MoTVLA.from_preset("debug").save_pretrained(tmp_path / "m")

    def limit():  # the child's address space: what python + torch map at start (~3 GB here) and 4 GB more
        resource.setrlimit(resource.RLIMIT_AS, (7 * 2**30, 7 * 2**30))

    r = subprocess.run([sys.executable, "-c", _HUGE_CONFIG, str(tmp_path / "m")], capture_output=True, text=True,
                       preexec_fn=limit, timeout=300)  # fmt: skip
    assert "REFUSED" in r.stdout and "shape mismatch" in r.stdout, (r.stdout, r.stderr[-2000:])
