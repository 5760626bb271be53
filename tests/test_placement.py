"""Device and dtype on every inference path (#35 item 1): ``--device`` / ``--dtype`` resolved once
(:mod:`motvla.inference.placement`), reaching every weight of the policy and its backbone, with the fingerprints
of the stored weights still recognised after the cast. On this CPU-only machine the GPU cases are the ``gpu``
suite's (tests/test_gpu.py); here: the CPU in bf16, the choices ``auto`` makes, and the refusals."""

from __future__ import annotations

import json
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

from motvla.cli import main
from motvla.core.errors import ConfigError
from motvla.core.names import DType
from motvla.inference import placement as pl
from motvla.inference.placement import Placement, placement, precision_dtype

FIXTURES = (
    Path(__file__).parent / "fixtures" / "pre_move"
)  # a tiny stage-2 checkpoint, its backbone, an export


def test_auto_is_this_processs_gpu_and_bf16_where_the_device_has_it(monkeypatch):
    assert set(typing.get_args(DType)) == {"auto", *pl.DTYPES}
    for flag, want in ((True, torch.bfloat16), (False, torch.float32), (None, torch.float32)):
        monkeypatch.setattr(pl, "native_bf16", lambda flag=flag: flag)
        assert placement() == Placement(torch.device("cpu"), want)  # no GPU here
    assert (
        placement("cpu", "fp16").dtype is torch.float16
        and placement("cpu", "bfloat16").dtype is torch.bfloat16
    )
    # with GPUs, auto is the launcher's local rank's (only the device is resolved: nothing is allocated)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert pl.resolve_device("auto") == torch.device("cuda", 1)
    # the precision a Lightning run computes in is the rollout policy's
    assert [precision_dtype(p) for p in ("bf16-mixed", "bf16-true", "16-mixed", "32-true", None)] == [
        torch.bfloat16, torch.bfloat16, torch.float16, torch.float32, torch.float32,
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("device", "dtype", "message"),
    [
        ("cuda", "auto", "this machine has no CUDA GPU torch can use; use --device cpu"),
        ("mps", "auto", "motvla places models on cpu or cuda"),
        ("tpu", "auto", "is not a device: use auto, cpu, cuda or cuda:N"),
        ("cpu", "int8", "--dtype 'int8': use one of auto, fp32, bf16, fp16"),
    ],
)
def test_a_device_or_dtype_that_cannot_work_is_named(device, dtype, message, capsys):
    if torch.cuda.is_available() and device == "cuda":
        pytest.skip("this machine has a GPU")
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        placement(device, dtype)
    if dtype == "auto":  # through a command: one line, exit 2, before the checkpoint is read
        with pytest.raises(SystemExit) as e:
            main(["act", "--checkpoint", str(FIXTURES / "policy_dp"), "--device", device])
        assert e.value.code == 2 and message in capsys.readouterr().err


def _floating(module: torch.nn.Module) -> set[torch.dtype]:
    return {t.dtype for t in [*module.parameters(), *module.buffers()] if t.is_floating_point()}


@pytest.mark.parametrize("which", ["stage-2 checkpoint", "export"])
def test_the_dtype_reaches_every_weight_and_the_policy_still_acts(which):
    """bf16 on the CPU: every floating weight of the action expert and of the stage-1 backbone is bf16 (the
    backbone's recorded hash was checked on the stored fp32 weights, before the cast: the load would refuse
    otherwise); the backbone's h^DE and the expert's noise prediction on fixed inputs are within 3% (relative) of
    fp32's and the decoded motion step is the same text. bf16 keeps 8 mantissa bits (0.4% per rounding); measured
    here 0.6% for h^DE and 0.3% for the prediction, where a policy that read its inputs wrongly is 100% off. The
    actions of the fixed observations are finite."""
    from motvla.inference.policy import Policy

    path, backbone = (FIXTURES / "policy_dp", None) if which == "export" else (FIXTURES / "stage2.ckpt", str(FIXTURES / "stage1.ckpt"))  # fmt: skip
    got = dict(np.load(FIXTURES / "actions.npz"))
    out = {}
    for dtype in ("fp32", "bf16"):
        policy = Policy.from_checkpoint(path, backbone_ckpt=backbone, device="cpu", dtype=dtype)
        want = torch.float32 if dtype == "fp32" else torch.bfloat16
        assert policy.dtype is want and _floating(policy.expert) == {want}
        out[dtype] = _reason_and_predict(policy, got)
        if policy.backbone is not None:
            assert _floating(policy.backbone) == {want}
        for k in range(len(got["state"])):
            policy.reset(seed=0)
            assert np.isfinite(
                policy.act({key: got[key][k] for key in ("state", "extra", "privileged", "rgb")})
            ).all()
    (h32, e32, t32), (h16, e16, t16) = out["fp32"], out["bf16"]
    if h32 is not None:
        assert t16 == t32 and float((h16 - h32).norm() / h32.norm()) < 0.03
    assert float((e16 - e32).norm() / e32.norm()) < 0.03


def _reason_and_predict(policy, got):
    """(h^DE of the first observation or None, the expert's noise prediction on fixed inputs, the motion step)."""
    c = policy.expert.config
    g = torch.Generator().manual_seed(0)
    h = m = text = None
    if policy.backbone is not None:
        state = got["state"][0][None] if policy.backbone.config.state_dim else None
        h, m, text = policy.reason(got["rgb"][0], state)
    x = torch.randn(1, c.action_horizon, c.action_dim, generator=g)
    state = torch.randn(1, c.obs_horizon, c.state_dim, generator=g)
    rgb = torch.randint(
        0, 255, (1, c.obs_horizon, c.image_size, c.image_size, 3), generator=g, dtype=torch.uint8
    )
    with torch.no_grad():
        cond, mask = policy.expert.encode_condition(state, rgb if c.use_images else None, h, m)
        eps = policy.expert(x, torch.tensor(10), cond, mask).float()
    return (None if h is None else h.float()), eps, text


def test_commands_take_device_and_dtype(tmp_path, capsys):
    """``act --dtype bf16`` acts in bf16 (its JSON says where); ``reason`` / ``chat`` / ``demo`` build through
    load_model, which places every weight."""
    from motvla.cli.commands import load_model

    npy = tmp_path / "s.npy"
    got = dict(np.load(FIXTURES / "actions.npz"))
    np.save(npy, got["state"][0])
    from PIL import Image

    Image.fromarray(got["rgb"][0]).save(tmp_path / "frame.png")
    main(["act", "--checkpoint", str(FIXTURES / "policy_dp"), "--state", str(npy), "--obs",
          f"{{extra: {_save(tmp_path, 'e', got['extra'][0])}}}",
          "--image", str(tmp_path / "frame.png"), "--device", "cpu", "--dtype", "bf16", "--json"])  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["device"] == "cpu" and out["dtype"] == "bfloat16" and np.isfinite(out["chunk"]).all()
    model = load_model(str(FIXTURES / "stage1.ckpt"), "debug", device="cpu", dtype="bf16")
    assert _floating(model) == {torch.bfloat16}
    assert _floating(load_model(None, "debug", device="cpu", dtype="fp32")) == {torch.float32}


def _save(d: Path, name: str, a) -> Path:
    p = d / f"{name}.npy"
    np.save(p, np.asarray(a, np.float32))
    return p


def test_the_rollout_policy_acts_in_the_runs_precision_on_the_modules_device():
    """The rollout callback places its policy on the training module's device in the run's precision (a
    bf16-mixed run: bf16), instead of rank 0's CPU in fp32; the policy it builds from a checkpoint's ``motvla``
    section (what ``Policy.from_module`` reads off the live module) is then bf16 throughout."""
    import types

    import lightning as L

    from motvla.inference.checkpoints import read_checkpoint
    from motvla.inference.policy import Policy
    from motvla.train.callbacks.rollout import rollout_placement

    trainer = L.Trainer(accelerator="cpu", precision="bf16-mixed", logger=False, enable_checkpointing=False)
    place = rollout_placement(trainer, types.SimpleNamespace(device=torch.device("cpu")))
    assert place == Placement(torch.device("cpu"), torch.bfloat16)
    meta = read_checkpoint(FIXTURES / "stage2.ckpt")["motvla"]
    policy = Policy.from_meta(meta, backbone_ckpt=str(FIXTURES / "stage1.ckpt"), place=place)
    assert _floating(policy.expert) == {torch.bfloat16} and _floating(policy.backbone) == {torch.bfloat16}


def test_the_7b_base_is_built_for_a_device_without_an_fp32_copy_on_the_host():
    """MoTVLA-14B (the ``7b`` preset, BAGEL-shaped: 14.6B parameters, 58 GB in fp32) built for a device in bf16 the
    way ``load_stage1`` builds a base from weight directories (DeviceBuild), on the meta device with the files'
    tensors stood in by meta tensors (tests/helpers/meta_7b_build.py, in its own process). Every parameter ends on
    the device in bf16, and what the host computes stays small: the tensors the files leave out and the buffers
    computed at build (queries, the state token, BAGEL's 70x70 position table; measured 0.56 GB, 1% of the fp32
    backbone) and the peak resident memory grows by 0.4 GB. The bounds (5% of the fp32 backbone, 3 GiB) leave room
    for those parts while a build that materialised the backbone on the host in fp32 would compute all 58 GB;
    the process's data segment is capped at 12 GiB so that such a build fails here rather than swap the machine."""
    import resource
    import subprocess
    import sys

    cap = 12 << 30

    def limit():
        resource.setrlimit(resource.RLIMIT_DATA, (cap, cap))

    helper = Path(__file__).parent / "helpers" / "meta_7b_build.py"
    run = subprocess.run(
        [sys.executable, str(helper)], capture_output=True, text=True, preexec_fn=limit, timeout=300
    )
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["used"] and got["parameters"] > 14e9
    assert got["param_devices"] == ["meta"] and got["float_dtypes"] == ["torch.bfloat16"]
    assert got["computed_cpu_bytes"] < 0.05 * got["fp32_backbone_bytes"], got
    assert got["peak_rss_after"] - got["peak_rss_before"] < 3 << 30, got
