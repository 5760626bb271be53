"""Sharded and multi-process training on CPU (2 processes over gloo): the strategy fragments, what each process
holds, sharded checkpoints resumed, weight directories built into the shards (launchers, validation and shard
reading on 2 processes: tests/test_multiprocess.py)."""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from helpers.models import fast_hidden, tiny_siglip_dir
from helpers.multi_process import (
    EXT_DIR,
    HELPERS_DIR,
    fit_on_2,
    procedural_stage1_yaml,
    report_callback,
    reports,
    strategy_run,
)
from helpers.shared import build_once
from helpers.stages import ROOT, stage2_yaml

# ------------------------------------------------------------------------ #15: strategies as configuration


STRATEGIES = ("ddp", "deepspeed_zero2", "deepspeed_zero3", "fsdp2")

# the tests that read _resumed's runs go to one pytest-xdist worker, which makes them once
RESUMED = pytest.mark.xdist_group("resumed")


def _stage2_yaml(tmp_path, features: Path, stage1: Path, steps: int) -> Path:
    """Stage 2 as shipped (images, h^DE from a feature cache: the scale path) on demo-like episodes, a tiny
    expert, batches of 4. ``features``: the shared episodes and their cache (conftest's ``features``)."""
    cfg = stage2_yaml(tmp_path, features / "features", stage1, steps)
    c = yaml.safe_load(cfg.read_text())
    c["model"]["init_args"].update(hde="cache", warmup_steps=1)  # steps that move the weights from the first
    c["data"]["init_args"].update(use_hde=True, prompt_choice="first")
    cfg.write_text(yaml.safe_dump(c))
    return cfg


@pytest.mark.distributed
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_stage1_trains_under_each_strategy_fragment(strategy, tmp_path_factory):
    """Stage 1 on 2 processes under each fragment's strategy (the fixed-batch runs that
    :func:`test_two_processes_train_like_one_on_the_same_global_batch` compares; the fragments through `motvla fit`
    and a stage file: stage 0's and stage 2's strategy tests): what each process holds, and ZeRO's checkpoint
    directory consolidated as DeepSpeed's zero_to_fp32 does."""
    if strategy.startswith("deepspeed"):
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    run = _fixed_dir(tmp_path_factory, strategy)
    a, b = reports(run)
    assert a["global_step"] == b["global_step"] == 6
    total, trainable = a["total_params"], a["trainable_params"]
    assert 0 < trainable < total
    # AdamW keeps two moments per trainable element, none for the frozen generalist (it holds 99% of the
    # debug preset's parameters, the vocabulary embedding most); ZeRO and FSDP2 keep half on each process
    # (padding to even shards: the 5% margin)
    for r in (a, b):
        want = 2 * trainable / (1 if strategy == "ddp" else 2)
        assert want * 0.95 <= r["optimizer_state"] <= want * 1.05, (strategy, r["optimizer_state"], trainable)
    if strategy in ("deepspeed_zero3", "fsdp2"):
        for r in (a, b):  # about half of every parameter on each process (padding to even shards)
            assert 0.45 * total <= r["local_params"] <= 0.55 * total, (strategy, r["local_params"], total)
    else:
        assert a["local_params"] == b["local_params"] == total
    assert all(map(math.isfinite, a["losses"] + b["losses"]))
    if strategy in ("deepspeed_zero3", "fsdp2"):
        _planner_agrees(_fixed_on_2(tmp_path_factory, strategy)["model_args"], strategy, a)
    if strategy.startswith("deepspeed"):
        _consolidates_as_zero_to_fp32(run / "ckpt" / "last.ckpt")


@pytest.mark.distributed
@pytest.mark.parametrize(
    "strategy",
    ["ddp", "deepspeed_zero2", *(pytest.param(s, marks=RESUMED) for s in ("deepspeed_zero3", "fsdp2"))],
)
def test_stage2_trains_under_each_strategy_fragment(strategy, stage1, features, tmp_path_factory, tmp_path):
    """Stage 2 (the action expert over a feature cache) under each fragment: the expert's parameters and AdamW
    moments split in two under ZeRO-3 / FSDP2 (moments also under ZeRO-2), and the checkpoint's EMA weights
    (gathered whole from the shards) are the same on both processes and resume under another strategy.

    Under ZeRO-3 and FSDP2 what is measured is the resumed half of the cut-and-resume runs (steps 3-4, after the
    optimizer and the shards were restored from step 2's checkpoint), which the resume comparison runs anyway;
    DDP and ZeRO-2, which that comparison does not run, train 4 steps of their own."""
    if strategy.startswith("deepspeed"):
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    if strategy in ("ddp", "deepspeed_zero2"):
        run = tmp_path
        a, b = strategy_run(tmp_path, strategy, cfg=_stage2_yaml(tmp_path, features, stage1, 4))
    else:
        run = _resumed(tmp_path_factory, strategy, stage1, features) / "ae_dp"
        a, b = reports(run)
    assert a["global_step"] == b["global_step"] == 4
    total, trainable = a["total_params"], a["trainable_params"]
    assert trainable == total  # the action expert trains whole
    for r in (a, b):  # padding to even shards: the 5% margin
        want = 2 * trainable / (1 if strategy == "ddp" else 2)
        assert want * 0.95 <= r["optimizer_state"] <= want * 1.05, (strategy, r["optimizer_state"], trainable)
    if strategy in ("deepspeed_zero3", "fsdp2"):
        for r in (a, b):
            assert 0.45 * total <= r["local_params"] <= 0.55 * total, (strategy, r["local_params"], total)
    else:
        assert a["local_params"] == b["local_params"] == total
    assert a["losses"] and all(map(math.isfinite, a["losses"] + b["losses"]))
    from motvla.inference.checkpoints import read_checkpoint

    meta = read_checkpoint(run / "ckpt" / "last.ckpt")["motvla"]
    if strategy.startswith("deepspeed"):
        _consolidates_as_zero_to_fp32(run / "ckpt" / "last.ckpt")
    ema = meta["ema_state_dict"]
    assert sum(v.numel() for v in ema.values()) == total  # whole tensors, not this process's part
    from motvla.inference.policy import Policy

    policy = Policy.from_checkpoint(run / "ckpt" / "last.ckpt")
    assert sum(p.numel() for p in policy.expert.parameters()) == total


def _consolidates_as_zero_to_fp32(ckpt: Path) -> None:
    """motvla's consolidation of a ZeRO directory (its files read with the safe loader) gives DeepSpeed's
    ``zero_to_fp32`` result (which unpickles them unsafely: run here on motvla's own checkpoint), tensor for tensor
    and bit for bit."""
    import contextlib
    import io

    from deepspeed.utils.zero_to_fp32 import get_fp32_state_dict_from_zero_checkpoint

    from motvla.inference.checkpoints import read_checkpoint

    got = read_checkpoint(ckpt)["state_dict"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        want = get_fp32_state_dict_from_zero_checkpoint(str(ckpt), exclude_frozen_parameters=True)
    want = {k.removeprefix("_forward_module."): v for k, v in want.items()}
    assert got and set(got) == set(want), set(got) ^ set(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape and torch.equal(got[k], v), k


def _planner_agrees(model_args: dict, strategy: str, measured: dict) -> None:
    """`motvla plan` for the same stage-1 model arguments, strategy, 2 GPUs and the precision the run used: its
    parameter and optimizer bytes per process within 10% of what a process held (the issue's bound)."""
    from motvla.train.plan import count_stage1, per_gpu

    m = count_stage1(model_args)
    g = per_gpu(m, strategy, 2, measured["precision"], batch=4, seq=512)
    moments = g.optimizer - g.master  # what torch's AdamW holds (DeepSpeed keeps its fp32 copy elsewhere)
    assert abs(g.params - measured["local_param_bytes"]) <= 0.1 * measured["local_param_bytes"], (g, measured)
    assert abs(moments - measured["optimizer_bytes"]) <= 0.1 * measured["optimizer_bytes"], (g, measured)


def _fixed_batch_fit(strategy: str, devices: int, tmp_path) -> dict:
    out = tmp_path / f"{strategy}.json"
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(EXT_DIR)}
    r = subprocess.run(
        [sys.executable, str(HELPERS_DIR / "fixed_batch_fit.py"), strategy, str(devices), str(out)],
        capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-5000:]
    return json.loads(out.read_text())


@pytest.fixture(scope="session")
def single_process(tmp_path_factory):
    """The one-process run the four strategies are compared with, made once per test run (also under xdist)."""
    d = build_once(tmp_path_factory, "single_process", lambda d: _fixed_batch_fit("single", 1, d))
    return json.loads((d / "single.json").read_text())


@pytest.mark.distributed
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_two_processes_train_like_one_on_the_same_global_batch(strategy, single_process, tmp_path_factory):
    """6 steps on the same 6 global batches of 8 (2 x 4 on two processes), fp32: the held-out loss afterwards.

    Measured: 9.5465 on one process, 9.5489 under every strategy (the four agree to 1e-6). They differ from
    one process because a process's loss is the mean over its own answer tokens and the gradients of the two
    are averaged, where one process takes the mean over all tokens of the batch: 0.03% here. 0.5% bounds that
    weighting with room and still fails a run whose processes do not train on their own halves (a control
    where both train on the first half: 9.7627, 2.3% off)."""
    if strategy.startswith("deepspeed"):
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    got = _fixed_on_2(tmp_path_factory, strategy)
    want = single_process["held_out_loss"]
    assert abs(got["held_out_loss"] - want) / want < 0.005, (strategy, got["held_out_loss"], want)
    assert got["train_losses"][-1] < got["train_losses"][0]


def _fixed_dir(tmp_path_factory, strategy: str) -> Path:
    """The directory of :func:`_fixed_batch_fit` on 2 processes under ``strategy``, run once per test run (read by
    the strategy test, the comparison with one process and, ZeRO-3's, the offload test)."""
    return build_once(tmp_path_factory, f"fixed-{strategy}", lambda d: _fixed_batch_fit(strategy, 2, d))


def _fixed_on_2(tmp_path_factory, strategy: str) -> dict:
    """What rank 0 of :func:`_fixed_dir`'s run wrote (losses, held-out loss, optimizer, model arguments)."""
    return json.loads((_fixed_dir(tmp_path_factory, strategy) / f"{strategy}.json").read_text())


@pytest.mark.distributed
def test_zero3_with_optimizer_offload_starts_and_trains_as_zero3(tmp_path_factory):
    """configs/strategy/deepspeed_zero3_offload.yaml (parameters and optimizer state offloaded to the CPU): the
    stages hand DeepSpeed its own CPU Adam there (a torch optimizer is refused by DeepSpeed's engine for an
    offloaded optimizer, so this fragment could not start before #35), and the 6 fixed batches on 2 processes give
    ZeRO-3's training and held-out losses. CPU Adam computes the AdamW update in its own fused C++ loop, so the
    losses may differ in rounding only: measured, the 6 training losses equal and the held-out loss 1e-7 apart
    (relative). 1e-4 leaves room for other CPUs' vector widths; the 6 steps move the held-out loss by 25%, so an
    update that differs in kind (another learning rate, betas or decay) shows far beyond it."""
    pytest.importorskip("deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)")
    got = _fixed_on_2(tmp_path_factory, "deepspeed_zero3_offload")
    want = _fixed_on_2(tmp_path_factory, "deepspeed_zero3")
    assert got["optimizer"] == "DeepSpeedCPUAdam" and want["optimizer"] == "AdamW", (got, want)
    for a, b in zip(got["train_losses"], want["train_losses"], strict=True):
        assert abs(a - b) <= 1e-4 * abs(b), (got["train_losses"], want["train_losses"])
    assert abs(got["held_out_loss"] - want["held_out_loss"]) <= 1e-4 * want["held_out_loss"], (got, want)


def _cut_and_resume(d: Path, strategy: str, stage: str, stage1: Path, features: Path, rollout: bool) -> None:
    """2 steps of a stage under ``strategy`` on 2 processes, saved; then ``--ckpt_path last`` to step 4. Writes the
    consolidated checkpoint at step 2 to ``d/at2.pt`` (step 4's is ``d/ckpt/last.ckpt``) and what each process holds
    after the resumed run to ``d/report`` (:class:`shard_report.ShardReport`). Stage 2 validates on all 13 windows
    of its one held-out shard (uneven over 2 processes) and, with ``rollout``, rolls the policy out on ManiSkill at
    the end of the resumed run (the rollout callback under the strategy).

    In fp32 (``32-true``) whatever the stage file says: on a CPU with native bf16 the file's ``bf16-mixed`` is
    kept, and DeepSpeed's bf16 casts the module to bf16 before its fp32 master copy is made, so a ZeRO run starts
    from bf16-rounded weights where DDP's autocast keeps fp32 ones (measured: 2.4e-4 apart at a 0.07 scale before
    any step, while the first 2 steps move a weight by 3e-5). That is DeepSpeed's precision, not the checkpoint's
    save and load, which is what these runs compare."""
    from motvla.inference.checkpoints import read_checkpoint

    cfg = procedural_stage1_yaml(d, 4) if stage == "de_sft" else _stage2_yaml(d, features, stage1, 4)
    c = yaml.safe_load(cfg.read_text())
    c["trainer"]["callbacks"].append(report_callback(d))
    if stage == "ae_dp":
        c["trainer"]["limit_val_batches"] = None
    cfg.write_text(yaml.safe_dump(c))
    fp32 = "--trainer.precision=32-true"
    r = fit_on_2(cfg, strategy, d, "--trainer.max_steps=2", fp32)
    assert r.returncode == 0, r.stderr[-5000:]
    at2 = read_checkpoint(d / "ckpt" / "last.ckpt")
    torch.save({"global_step": at2["global_step"], "state_dict": at2["state_dict"]}, d / "at2.pt")
    if rollout:
        c["trainer"]["callbacks"].append(
            {"class_path": "motvla.train.callbacks.rollout.RolloutEvaluation",
             "init_args": {"num_episodes": 1, "max_steps": 4, "every_n_validations": 0, "video_episodes": 0,
                           "progress": False}}
        )  # fmt: skip
        c["model"]["init_args"]["num_inference_steps"] = 2
        cfg.write_text(yaml.safe_dump(c))
    r = fit_on_2(cfg, strategy, d, "--ckpt_path=last", fp32)
    assert r.returncode == 0, r.stderr[-5000:]


def _resumed(tmp_path_factory, strategy: str, stage1: Path, features: Path) -> Path:
    """Both stages cut and resumed under ``strategy`` (:func:`_cut_and_resume`: ``<dir>/de_sft``, ``<dir>/ae_dp``),
    run once per test run under ZeRO-3 and FSDP2: the resume comparison, stage 2's strategy test and the rollout
    under sharding all read these runs (8 launches of 2 processes instead of 12)."""
    import importlib.util

    rollout = importlib.util.find_spec("mani_skill") is not None

    def build(d: Path) -> None:
        for stage in ("de_sft", "ae_dp"):
            (d / stage).mkdir()
            _cut_and_resume(d / stage, strategy, stage, stage1, features, rollout and stage == "ae_dp")

    return build_once(tmp_path_factory, f"resumed-{strategy}", build)


@pytest.mark.distributed
@RESUMED
@pytest.mark.parametrize("strategy", ("deepspeed_zero3", "fsdp2"))
def test_sharded_checkpoints_resume_at_their_step(strategy, stage1, features, tmp_path_factory, tmp_path):
    """Stage 1 and stage 2 under a sharding strategy: 2 steps saved as a sharded directory, then resumed with
    ``--ckpt_path last`` to step 4, ending where the same cut and resume under DDP ends (weights, optimizer
    moments and schedule restored from the shards as from DDP's file).

    The reference is the same cut and resume under DDP, whose checkpoint is one file loaded strictly, so that
    the comparison is of the sharded save and load alone (in fp32: see ``_cut_and_resume``). Measured: the sharded
    runs end within 6e-6 (stage 1) and 1e-6 (stage 2) of DDP's, relative to each tensor's largest value, except
    stage 1's attention biases under ZeRO-3 (1.4e-5: they start at zero, so their largest value is 4 steps of
    updates); one step moves a tensor by 4e-4 (median; stage 1). The bound, 3e-5, is 2x the largest measured error
    and 15x below a step, so a resume that lost its weights (the loads are not strict: the frozen base is in no
    checkpoint) or its optimizer's moments fails."""
    pytest.importorskip("deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)")
    from motvla.inference.checkpoints import read_checkpoint, sharded_format

    runs = _resumed(tmp_path_factory, strategy, stage1, features)
    ref = _resumed(tmp_path_factory, "ddp", stage1, features)
    for stage in ("de_sft", "ae_dp"):
        at2 = torch.load(runs / stage / "at2.pt", weights_only=True)
        got = read_checkpoint(runs / stage / "ckpt" / "last.ckpt")
        assert sharded_format(runs / stage / "ckpt" / "last.ckpt") == (
            "deepspeed" if strategy.startswith("deep") else "dcp"
        )
        ref2 = torch.load(ref / stage / "at2.pt", weights_only=True)
        want = read_checkpoint(ref / stage / "ckpt" / "last.ckpt")
        assert at2["global_step"] == 2 and got["global_step"] == want["global_step"] == 4, stage
        assert set(got["state_dict"]) == set(want["state_dict"]) == set(at2["state_dict"]), stage
        assert got["state_dict"], stage
        for k, v in want["state_dict"].items():
            moved = float((v.float() - ref2["state_dict"][k].float()).abs().max())
            err = float((got["state_dict"][k].float() - v.float()).abs().max())
            scale = float(v.float().abs().max()) + 1e-8
            assert err <= 3e-5 * scale, (stage, k, err, scale, moved)
    # the sharded stage-1 directory exported and reloaded strictly reasons as DDP's checkpoint file does
    from motvla import MoTVLA
    from motvla.cli import main

    hidden = []
    for ckpt, out in ((runs / "de_sft" / "ckpt" / "last.ckpt", tmp_path / "export"),
                      (ref / "de_sft" / "ckpt" / "last.ckpt", tmp_path / "export_ddp")):  # fmt: skip
        main(["export", "--checkpoint", str(ckpt), "--out", str(out)])
        hidden.append(fast_hidden(MoTVLA.from_pretrained(out)))
    torch.testing.assert_close(hidden[0], hidden[1], rtol=1e-3, atol=1e-4)


def _weight_dirs(tmp_path, kind: str, tokenizer) -> dict:
    """A stage-1 model source of each kind a sharded build reads: a Qwen2 + SigLIP pair (the connector is not in
    the files), a BAGEL directory (the patch embedding is transformed on read) and a save_pretrained directory
    (every tensor from the file, the state token's scaling a buffer)."""
    from transformers import Qwen2ForCausalLM

    from conftest import tiny_qwen2_config
    from motvla.model import MoTVLA

    if kind == "bagel":
        sys.path.insert(0, str(HELPERS_DIR))
        import bagel_reference as ref

        ref.write_checkpoint(tmp_path / "bagel", ref.TinyBagel(), tokenizer)
        return {"bagel_dir": str(tmp_path / "bagel"), "model_overrides": {"vision": {"image_size": 24}}}
    Qwen2ForCausalLM(tiny_qwen2_config(tie_word_embeddings=False)).save_pretrained(tmp_path / "qwen2")
    tokenizer.save_pretrained(tmp_path / "qwen2")
    siglip, _ = tiny_siglip_dir(tmp_path / "siglip")
    src = {"generalist_dir": str(tmp_path / "qwen2"), "vision_dir": str(siglip)}
    if kind == "qwen2+siglip":
        return {**src, "model_overrides": {"state_dim": 4}}
    with pytest.warns(UserWarning, match="connector"):
        model = MoTVLA.from_generalist(src["generalist_dir"], vision_dir=src["vision_dir"], state_dim=4)
    model.state_encoder.set_stats({"min": [-1.0] * 4, "max": [2.0] * 4})
    model.save_pretrained(tmp_path / "pretrained")
    return {"init_dir": str(tmp_path / "pretrained")}


@pytest.mark.distributed
@pytest.mark.parametrize(
    "strategy,kinds",
    [("fsdp2", ("qwen2+siglip", "bagel", "init_dir")), ("zero3", ("qwen2+siglip", "bagel"))],
    ids=("fsdp2", "zero3"),
)
def test_weight_directories_load_into_the_shards_as_the_whole_build(strategy, kinds, tokenizer, tmp_path):
    """FSDP2: built on the meta device, sharded, then filled from the files tensor by tensor; ZeRO-3: built inside
    deepspeed.zero.Init (partitioned as made), then each partition written. Either way the expert is mirrored part
    by part and the parameters the files lack are drawn per name: for each kind of weight directory, each process
    holds half of the model, and its part is exactly the whole build's (same files, same init_seed), buffers
    included. One launch builds every kind."""
    if strategy == "zero3":
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    hps = {}
    for kind in kinds:
        (tmp_path / kind).mkdir()
        hps[kind] = _weight_dirs(tmp_path / kind, kind, tokenizer)
    out = tmp_path / "report.json"
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(EXT_DIR)}
    r = subprocess.run(
        [sys.executable, str(HELPERS_DIR / "sharded_build.py"), strategy, str(out), json.dumps(hps)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-5000:]
    got = json.loads(out.read_text())
    assert sorted(got) == sorted(kinds)
    for kind, reps in got.items():
        for rep in reps:
            assert rep["sharded"], (kind, rep)
            held = rep["held"]
            # padding to even shards: the 5% margin
            assert 0.45 * held["total_params"] <= held["local_params"] <= 0.55 * held["total_params"], (
                kind,
                rep,
            )
            assert rep["max_diff"] == 0.0, (kind, rep)
            assert rep["buffers_equal"], (kind, rep)


@pytest.mark.distributed
@pytest.mark.parametrize("strategy", ("fsdp2", "deepspeed_zero3"))
def test_stage1_from_a_weight_directory_trains_built_into_the_shards(strategy, tokenizer, tmp_path):
    """`motvla fit` from a Qwen2 + SigLIP pair under the FSDP2 and ZeRO-3 fragments: the model is built into the
    shards (configure_model), the frozen generalist holds no optimizer state and the trained parts half of theirs."""
    if strategy.startswith("deepspeed"):
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    hp = _weight_dirs(tmp_path, "qwen2+siglip", tokenizer)
    cfg = procedural_stage1_yaml(tmp_path, 4)
    c = yaml.safe_load(cfg.read_text())
    c["model"]["init_args"].update(
        preset=None, generalist_dir=hp["generalist_dir"], vision_dir=hp["vision_dir"]
    )
    c["model"]["init_args"]["trainable"] = ["expert", "queries", "connector"]
    c["data"]["init_args"]["tokenizer_dir"] = hp["generalist_dir"]
    cfg.write_text(yaml.safe_dump(c))
    a, b = strategy_run(tmp_path, strategy, cfg=cfg)
    assert a["global_step"] == b["global_step"] == 4
    assert a["built_into_shards"] and b["built_into_shards"]
    total, trainable = a["total_params"], a["trainable_params"]
    for r in (a, b):
        assert 0.45 * total <= r["local_params"] <= 0.55 * total, r
        want = 2 * trainable / 2
        assert want * 0.95 <= r["optimizer_state"] <= want * 1.05, (r["optimizer_state"], trainable)
    assert all(map(math.isfinite, a["losses"] + b["losses"]))


@pytest.mark.sim
@pytest.mark.distributed
@RESUMED
@pytest.mark.parametrize("strategy", ("fsdp2", "deepspeed_zero3"))
def test_stage2_rolls_out_on_maniskill_at_fit_end_under_sharded_strategies(
    strategy, stage1, features, tmp_path_factory
):
    """The rollout callback under ZeRO-3 / FSDP2: every process gathers the EMA weights whole (a gather on rank 0
    alone would hang), rank 0 rolls the policy out on ManiSkill and logs the success rate, and both processes end.
    The run is the resumed stage-2 run of the cut-and-resume comparison, which carries the callback."""
    if strategy.startswith("deepspeed"):
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    pytest.importorskip("mani_skill", reason="the sim extra (scripts/setup.sh installs it by default)")
    run = _resumed(tmp_path_factory, strategy, stage1, features) / "ae_dp"
    a, b = reports(run)
    assert a["global_step"] == b["global_step"] == 4
    rows = [r for f in run.rglob("metrics.csv") for r in csv.DictReader(f.open())]
    logged = [r for r in rows if r.get("rollout/PickCube-v1/success_once")]
    assert len(logged) == 1, [k for k in (rows[0] if rows else {}) if k.startswith("rollout")]
    assert float(logged[0]["rollout/PickCube-v1/errors"]) == 0


@pytest.mark.distributed
@pytest.mark.parametrize("strategy", ("deepspeed_zero3", "fsdp2"))
def test_stage0_trains_the_generalist_side_under_the_sharding_fragments(strategy, tmp_path):
    """Stage 0 (stages/generalist_pretrain.yaml) on 2 processes under the fragments that shard the parameters: the
    generalist side trains (next-token loss through the generalist alone), AdamW's moments for it split in two.
    DDP and ZeRO-2 hand the stage's trained set to the same code as stage 1's (its strategy test), so they are
    not run again here."""
    if strategy.startswith("deepspeed"):
        pytest.importorskip(
            "deepspeed", reason="the deepspeed extra (scripts/setup.sh installs it by default)"
        )
    stage1 = yaml.safe_load(procedural_stage1_yaml(tmp_path, 4).read_text())
    c = yaml.safe_load((ROOT / "stages" / "generalist_pretrain.yaml").read_text())
    c["trainer"].update(
        {k: stage1["trainer"][k] for k in ("logger", "default_root_dir", "enable_progress_bar")}
    )
    c["trainer"].update(val_check_interval=2, limit_val_batches=1)
    c["trainer"]["callbacks"][0]["init_args"].update(dirpath=str(tmp_path / "ckpt"), every_n_train_steps=2)
    c["trainer"]["callbacks"][2]["init_args"] = {"meteor": False}
    d = stage1["data"]["init_args"]
    c["data"]["init_args"].update(
        train=d["train"], val=d["val"], num_workers=0, samples_per_epoch=16, batch_size=4
    )
    c["model"]["init_args"].update(lr=3e-3, warmup_steps=1, total_steps=8)
    cfg = tmp_path / "generalist_pretrain.yaml"
    cfg.write_text(yaml.safe_dump(c))
    a, b = strategy_run(tmp_path, strategy, cfg=cfg)
    assert a["global_step"] == b["global_step"] == 4
    total, trainable = a["total_params"], a["trainable_params"]
    assert 0 < trainable < total  # the expert's side is frozen
    for r in (a, b):  # padding to even shards: the 5% margin
        want = 2 * trainable / (1 if strategy == "ddp" else 2)
        assert want * 0.95 <= r["optimizer_state"] <= want * 1.05, (strategy, r["optimizer_state"], trainable)
    assert all(map(math.isfinite, a["losses"] + b["losses"]))
    assert a["losses"][-1] < a["losses"][0]
