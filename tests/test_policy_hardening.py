"""Issue #33, the policy side: what a policy reads (observations, ``policy.json``, the weights' safetensors, a
backbone's ``config.json``, chat's stdin, bench's sizes) is refused by name where it is read, before it is used or
allocated, and a NaN / inf never leaves the policy as an action.

The policies here are real (a small action expert, the debug backbone) saved with :func:`motvla.inference.export.save_policy`,
the directory ``motvla export`` writes; the malformed files are copies of a real one with one thing changed."""

import io
import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from motvla.cli import main
from motvla.inference.export import save_policy
from motvla.inference.policy import Policy
from motvla.model.action_expert import ActionExpert, ActionExpertConfig
from motvla.model.weights import CheckpointError

SCHED = {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "prediction_type": "epsilon",
         "clip_sample": True}  # fmt: skip


def _stats(d, lo=-1.0, hi=1.0):
    return {"min": [lo] * d, "max": [hi] * d, "mean": [0.0] * d, "std": [1.0] * d}


def _policy(backbone=None) -> Policy:
    """A real policy around a small untrained expert (moved off its zero init, so that actions vary); the state's
    statistics span [-1, 1] in each of its 5 dimensions."""
    torch.manual_seed(0)
    hde_dim = backbone.config.hidden_size if backbone is not None else None
    cfg = ActionExpertConfig(action_dim=4, state_dim=5, action_horizon=6, obs_horizon=2, use_images=False,
                             width=32, depth=1, heads=2, hde_dim=hde_dim)  # fmt: skip
    expert = ActionExpert(cfg)
    with torch.no_grad():
        for p in expert.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    kw = {"hde": "none"}
    if backbone is not None:
        kw = {"hde": "online", "backbone": backbone, "task_prompts": ["Pick up the red cube."],
              "image_size": backbone.config.vision.image_size}  # fmt: skip
    return Policy.build(expert, scheduler=SCHED, normalization={"state": _stats(5), "actions": _stats(4)},
                  state_keys=["state"], num_inference_steps=2, n_action_steps=3, **kw)  # fmt: skip


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """A saved policy without reasoning (hde: none): policy.json + action_expert.safetensors."""
    return save_policy(_policy(), tmp_path_factory.mktemp("policy") / "policy")


@pytest.fixture(scope="module")
def exported_with_backbone(tmp_path_factory) -> Path:
    """A saved policy that reasons with the debug backbone (backbone/ with config.json and model.safetensors)."""
    from motvla import MoTVLA

    torch.manual_seed(0)
    return save_policy(_policy(MoTVLA.from_preset("debug").eval()), tmp_path_factory.mktemp("bb") / "policy")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _state(v0, dtype=np.float32) -> dict:
    return {"state": np.array([v0, 0.1, -0.2, 0.3, 0.0], dtype)}


# ---------------------------------------------------------------------- observations and actions


@pytest.mark.parametrize(
    "value, dtype, shown",
    [(np.nan, np.float32, "nan"), (np.inf, np.float32, "inf"), (1e300, np.float64, "inf")],
    ids=["nan", "inf", "float64-1e300-becomes-inf"],
)
def test_a_state_that_is_not_finite_after_the_cast_is_refused_by_name(exported, value, dtype, shown):
    p = Policy.from_checkpoint(exported)
    message = rf"observation 'state' holds 1 non-finite value\(s\) at index 0 \({shown}\)"
    with pytest.raises(ValueError, match=message) as e:
        p.act(_state(value, dtype))
    assert type(e.value).__name__ == "NonFiniteError"


def test_a_finite_state_far_outside_the_training_range_is_refused_and_one_within_the_margin_is_not(exported):
    p = Policy.from_checkpoint(exported)
    for extreme in (1e30, -1e30):  # finite, but NaN actions at a38464c
        p.reset()
        with pytest.raises(
            ValueError, match=r"observation 'state' is outside the range .* state\[0\] = -?1e\+30"
        ):
            p.act(_state(extreme))
    from motvla.inference.policy import STATE_MARGIN, StateOutOfRangeError

    # the statistics span [-1, 1] (range 2): accepted is [-1 - 2k, 1 + 2k]
    edge = 1 + 2 * STATE_MARGIN
    p.reset()
    assert np.isfinite(p.act(_state(0.99 * edge))).all()
    p.reset()
    with pytest.raises(StateOutOfRangeError, match=rf"accepted \[-{edge:g}, {edge:g}\]"):
        p.act(_state(1.01 * edge))


def test_a_dimension_the_demos_hardly_move_may_move_by_the_range_floor():
    """PickCube's evaluation turned the cube: its orientation component spanning [-0.023, 0.0086] in the demos reached
    0.206 (6.3 of its ranges outside); the floor of one unit admits that and still refuses what is past it."""
    from motvla.inference.policy import STATE_RANGE_FLOOR

    p = _policy()
    narrow = {"min": [-0.023] * 5, "max": [0.0086] * 5, "mean": [0.0] * 5, "std": [0.01] * 5}
    p = Policy.build(p.expert, scheduler=SCHED, normalization={"state": narrow, "actions": _stats(4)},
               state_keys=["state"], hde="none", num_inference_steps=2, n_action_steps=3)  # fmt: skip
    assert np.isfinite(p.act({"state": np.full(5, 0.206, np.float32)})).all()
    p.reset()
    with pytest.raises(ValueError, match="outside the range the policy accepts"):
        p.act({"state": np.full(5, 0.0086 + 3.01 * STATE_RANGE_FLOOR, np.float32)})


def test_a_non_finite_action_is_an_error_never_returned():
    p = _policy()
    with torch.no_grad():
        p.expert.out.bias[0] = float("nan")  # weights gone bad: every chunk's first action dimension is NaN
    message = r"the denoised action chunk holds .* non-finite.*no action was taken"
    with pytest.raises(ValueError, match=message) as e:
        p.act(_state(0.1))
    assert type(e.value).__name__ == "NonFiniteError"
    assert not p.queue and p.last_chunk is None  # nothing planned is kept to be handed out later


def test_a_served_policy_names_an_extreme_state_to_its_client(exported):
    from motvla.serving import PolicyServer, RemotePolicy, ServerError, ServerThread

    with ServerThread(PolicyServer(Policy.from_checkpoint(exported), port=0)) as url, RemotePolicy(url) as c:
        with pytest.raises(ServerError, match="outside the range the policy accepts"):
            c.act(_state(1e30))
        c.reset()
        assert np.isfinite(c.act(_state(0.1))).all()  # the connection goes on


def test_act_refuses_a_nan_state_with_exit_code_2(exported, capsys):
    with pytest.raises(SystemExit) as e:
        main(["act", "--checkpoint", str(exported), "--state", "nan,0,0,0,0"])
    assert e.value.code == 2
    assert "--state holds 1 non-finite value(s) at index 0 (nan)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # finite as text, inf in float32
        main(["act", "--checkpoint", str(exported), "--state=1e39,0,0,0,0"])
    assert e.value.code == 2 and "(inf)" in capsys.readouterr().err


# ---------------------------------------------------------------------- policy.json and action_expert.safetensors


def _edit(meta: dict, path: str, value) -> dict:
    """``meta`` with the dotted key ``path`` set to ``value`` (removed where ``value`` is ``...``)."""
    meta = json.loads(json.dumps(meta))
    *parents, last = path.split(".")
    d = meta
    for k in parents:
        d = d[k]
    if value is ...:
        del d[last]
    else:
        d[last] = value
    return meta


BAD_CONFIGS = {
    "a list": (lambda m: [m], r"policy\.json holds a JSON list, not an object"),
    "no scheduler": (lambda m: _edit(m, "scheduler", ...), r"policy\.json: scheduler missing"),
    "no action_expert": (lambda m: _edit(m, "action_expert", ...), r"policy\.json: action_expert missing"),
    "width as text": (lambda m: _edit(m, "action_expert.width", "32"), r"action_expert .*'width' is '32' \(str\)"),
    "unknown beta schedule": (lambda m: _edit(m, "scheduler.beta_schedule", "cubic"), r"scheduler\.beta_schedule"),
    # 10**5 is past the cap (10**4) and still cheap where nothing checks it; a38464c allocated > 24 GB for 10**9
    "100,000 diffusion steps": (lambda m: _edit(m, "scheduler.num_train_timesteps", 10**5),
                                r"scheduler\.num_train_timesteps is 100000; expected an int in \[1, 10000\]"),
    "statistics of another width": (lambda m: _edit(m, "normalization.state.max", [1.0] * 7),
                                    r"normalization\.state has 5 min but 7 max"),
    "statistics with NaN": (lambda m: _edit(m, "normalization.actions.min", [0, None, 0, 0]),
                            r"normalization\.actions\.min is not a non-empty list of finite numbers"),
    "state_keys a string": (lambda m: _edit(m, "state_keys", "state"), r"policy\.json: state_keys is 'state'"),
    "unknown hde": (lambda m: _edit(m, "hde", "sometimes"), r"policy\.json: hde is 'sometimes'"),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD_CONFIGS, ids=list(BAD_CONFIGS))
def test_a_malformed_policy_json_is_named_with_its_key(exported, tmp_path, case):
    edit, message = BAD_CONFIGS[case]
    d = _copy(exported, tmp_path / "p")
    (d / "policy.json").write_text(json.dumps(edit(json.loads((d / "policy.json").read_text()))))
    with pytest.raises(CheckpointError, match=message):
        Policy.from_checkpoint(d)


def _header_of(file: Path) -> tuple[dict, bytes]:
    raw = file.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _with_header(header: dict, data: bytes) -> bytes:
    h = json.dumps(header).encode()
    return struct.pack("<Q", len(h)) + h + data


def _absurd_shape(file: Path) -> bytes:
    header, data = _header_of(file)
    header["out.weight"]["shape"] = [10**12, 32]  # 128 TB of float32 declared over the same few bytes
    return _with_header(header, data)


def _nan_weight(file: Path) -> bytes:
    from safetensors.torch import load_file, save

    state = load_file(str(file))
    state["out.bias"][1] = float("nan")
    return save(state, metadata={"format": "pt"})


BAD_WEIGHTS = {
    "empty": (lambda f: b"", r"0 bytes: shorter than its 8-byte header length"),
    "truncated": (lambda f: f.read_bytes()[:500], r"header length is \d+ bytes but the file holds only 492"),
    "absurd header length": (lambda f: struct.pack("<Q", 1 << 60) + b"{}", r"the most a header can be is 100000000"),
    "header not JSON": (lambda f: struct.pack("<Q", 4) + b"\xff\xfe{]", r"its header does not parse"),
    "data cut short": (lambda f: f.read_bytes()[:-64], r"data_offsets .* outside the file's \d+ bytes"),
    "absurd shape": (_absurd_shape, r"tensor 'out\.weight' declares shape \[1000000000000, 32\]"),
    "a NaN weight": (_nan_weight, r"tensor 'out\.bias' holds 1 NaN / inf value"),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD_WEIGHTS, ids=list(BAD_WEIGHTS))
def test_a_malformed_action_expert_safetensors_is_named(exported, tmp_path, case):
    make, message = BAD_WEIGHTS[case]
    d = _copy(exported, tmp_path / "p")
    f = d / "action_expert.safetensors"
    f.write_bytes(make(f))
    with pytest.raises(CheckpointError, match=rf"action_expert\.safetensors.*{message}"):
        Policy.from_checkpoint(d)


# Loads each directory of argv[2:] after a warm-up load of argv[1] (lazy imports, the tokenizer), printing per load
# the error and how far the process's peak RSS grew: a size allocated from a file shows up there.
_MEASURE = """
import json, resource, sys
from motvla.inference.policy import Policy

def peak():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

Policy.from_checkpoint(sys.argv[1])
out = []
for d in sys.argv[2:]:
    before = peak()
    try:
        Policy.from_checkpoint(d)
        err = None
    except Exception as e:
        err = f"{type(e).__name__}: {e}"
    out.append({"error": err, "grew": peak() - before})
print(json.dumps(out))
"""

GROWTH_LIMIT = 256 << 20
"""What a refused load may add to the peak RSS: the checks build on the meta device (nothing allocated) and read
headers only; the rest of a load (JSON, a few MB of weights) is tens of MB. The sizes declared below would allocate
1 GiB or more (computed in the test), four times this and more, so an allocation cannot hide under it."""


def test_sizes_declared_in_policy_json_and_the_backbone_config_allocate_nothing_before_the_weights_agree(
    exported, exported_with_backbone, tmp_path
):
    wide = _copy(exported, tmp_path / "wide")
    meta = json.loads((wide / "policy.json").read_text())
    meta["action_expert"]["width"] = 3072
    (wide / "policy.json").write_text(json.dumps(meta))
    with torch.device("meta"):
        declared_expert = 4 * sum(
            p.numel() for p in ActionExpert(ActionExpertConfig(**meta["action_expert"])).parameters()
        )
    big = _copy(exported_with_backbone, tmp_path / "big")
    cfg = json.loads((big / "backbone" / "config.json").read_text())
    cfg["hidden_size"] = 2048
    (big / "backbone" / "config.json").write_text(json.dumps(cfg))
    declared_embedding = 4 * cfg["vocab_size"] * cfg["hidden_size"]  # the token embeddings alone
    assert min(declared_expert, declared_embedding) > 4 * GROWTH_LIMIT
    run = subprocess.run([sys.executable, "-c", _MEASURE, str(exported_with_backbone), str(wide), str(big)],
                         capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    expert, backbone = json.loads(run.stdout.strip().splitlines()[-1])
    assert expert["error"].startswith("CheckpointError") and "policy.json" in expert["error"], expert
    assert "shapes differ" in expert["error"] and "width 3072" in expert["error"], expert
    assert backbone["error"].startswith("CheckpointError") and "backbone/config.json" in backbone["error"], (
        backbone
    )
    assert expert["grew"] < GROWTH_LIMIT and backbone["grew"] < GROWTH_LIMIT, (
        expert["grew"],
        backbone["grew"],
    )


def test_a_backbone_config_json_of_another_type_or_layer_count_is_named(exported_with_backbone, tmp_path):
    for key, value, message in (
        ("hidden_size", "64", r"config\.json is not a backbone config this motvla builds .*hidden_size"),
        # 200 debug layers are ~80 MB, safe to build where nothing checks first (a38464c); 10**8 would not be
        ("num_hidden_layers", 200, r"config\.json: num_hidden_layers is 200 but .* holds 2 such layers"),
    ):
        d = _copy(exported_with_backbone, tmp_path / key)
        cfg = json.loads((d / "backbone" / "config.json").read_text())
        (d / "backbone" / "config.json").write_text(json.dumps({**cfg, key: value}))
        with pytest.raises(CheckpointError, match=message):
            Policy.from_checkpoint(d)


# ---------------------------------------------------------------------- export over an earlier export


def test_an_export_replaces_an_earlier_export_whole_and_refuses_any_other_directory(
    stage1, exported, tmp_path, capsys
):
    from motvla import MoTVLA

    out = _copy(exported, tmp_path / "out")  # a stage-2 export
    main(["export", "--checkpoint", str(stage1), "--out", str(out)])  # stage 1 over it
    names = sorted(os.listdir(out))
    assert "policy.json" not in names and "action_expert.safetensors" not in names, (
        names
    )  # chat / serve read these
    assert json.loads((out / "motvla_export.json").read_text())["stage"] == "de_sft"
    assert ".motvla.lock" not in names and sorted(os.listdir(tmp_path)) == [
        "out"
    ]  # no lock, no temporary left
    assert "held an earlier export (policy.json): replaced it whole" in capsys.readouterr().out
    MoTVLA.from_pretrained(out)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        main(["export", "--checkpoint", str(stage1), "--out", str(other)])
    assert e.value.code == 2 and "is not an earlier output of motvla export" in capsys.readouterr().err
    assert sorted(os.listdir(other)) == ["keep.txt"] and sorted(os.listdir(tmp_path)) == ["notes", "out"]


# ---------------------------------------------------------------------- chat's stdin, bench's sizes


def test_chat_skips_a_line_that_is_not_utf8_and_keeps_the_conversation(monkeypatch, capsys):
    from motvla.cli.deploy import chat

    stdin = io.TextIOWrapper(io.BytesIO(b"hello\n\xff\xfe caf\xe9\n/tokens\n/exit\n"), encoding="utf-8")
    monkeypatch.setattr("sys.stdin", stdin)
    chat(preset="debug", max_new_tokens=2)
    out = capsys.readouterr().out
    assert "not valid UTF-8" in out and "the conversation is kept" in out
    tokens = int(out.split("you> [")[-1].split(" tokens of")[0])
    assert tokens > 0  # the first turn is still in the conversation after the bad line


def test_bench_chat_and_reason_refuse_a_preset_bigger_than_the_memory_before_building_it():
    # a38464c has neither function: there this fails on the import, before a 7b model is built
    from motvla.cli.deploy import bench, chat
    from motvla.inference.bench import available_memory, preset_bytes

    need = preset_bytes("7b")
    assert (
        need > 50 << 30
    )  # 14.6B parameters (the mirrored expert included) at 4 bytes: fp32 is the build's peak
    if (available_memory() or 0) >= need:
        pytest.skip(f"this machine has {need / 2**30:.0f} GiB available: the 7b preset would fit")
    from motvla.cli.commands import reason

    for call in (
        lambda: bench(preset="7b", dtype="fp32"),
        lambda: chat(preset="7b"),
        lambda: reason("Pick up the cube.", preset="7b"),
    ):
        with pytest.raises(
            ValueError, match=r"needs about 5\d\.\d GiB of memory but \d+\.\d GiB is available.*--force"
        ):
            call()


WORDS = ("Your", "meta", "task", "is:", "stack", "the", "red", "cube", "on", "top", "of", "the", "green", "cube",
         "and", "then", "move", "the", "arm", "back")  # fmt: skip


def test_bench_builds_a_long_prompt_in_a_few_encodes_and_refuses_one_past_the_context(monkeypatch):
    from motvla import MoTVLA
    from motvla.cli.deploy import bench
    from motvla.inference.bench import prompt_with_tokens

    m = MoTVLA.from_preset("debug")
    encode = m.prompts.encode
    calls = [0]

    def counted(*a, **kw):
        calls[0] += 1
        return encode(*a, **kw)

    def tokens(text: str) -> int:
        return len(encode([{"role": "user", "content": text}]).ids)

    monkeypatch.setattr(m.prompts, "encode", counted)
    for n in (37, 300, 2000):
        calls[0] = 0
        text = prompt_with_tokens(m, n)
        k = len(text.split())
        assert tokens(text) <= n < tokens(f"{text} {WORDS[k % len(WORDS)]}")  # the longest that fits
        # a handful (the estimate, its check, a step either side), where one encode per word was ~n of them
        assert calls[0] <= 12, (n, calls[0])
    with pytest.raises(ValueError, match=r"--prompt_tokens 100000 is longer than the model's context.*"
                                         r"max_position_embeddings 512; pass --prompt_tokens <= \d+"):  # fmt: skip
        bench(preset="debug", prompt_tokens=100000)


@pytest.mark.parametrize(
    ("path", "trained_hash", "said"),
    [
        ("../../elsewhere", "keep", r"backbone\.path is '\.\./\.\./elsewhere', which leads out"),
        ("/abs/backbone", "keep", r"backbone\.path is '/abs/backbone', which leads out"),
        ("backbone", None, r"backbone\.trained_hash is None, not the sha256"),
    ],
    ids=["dotdot", "absolute", "no hash"],
)
def test_an_exported_policys_backbone_stays_inside_it_and_is_its_own(
    exported_with_backbone, tmp_path, path, trained_hash, said
):
    """#33: policy.json's backbone.path was followed out of the export (``../../..``), and an absolute path with
    ``trained_hash: null`` loaded a foreign backbone as the policy's."""
    d = _copy(exported_with_backbone, tmp_path / "p")
    meta = json.loads((d / "policy.json").read_text())
    meta["backbone"]["path"] = path
    if trained_hash != "keep":
        meta["backbone"]["trained_hash"] = trained_hash
    (d / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=said):
        Policy.from_checkpoint(d)
