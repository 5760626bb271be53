"""Stage 2 (action-expert diffusion policy): the DiT, the feature cache, fit + resume, the Policy, overfitting."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from conftest import flat, make_trainer
from helpers.artifacts import EXTRA_LAYOUT, PROMPTS, demo_like_episode
from helpers.artifacts import write_episodes as _episodes
from motvla.cli import main
from motvla.data import EpisodeDataModule
from motvla.inference.policy import Policy
from motvla.model.action_expert import ActionExpert, ActionExpertConfig
from motvla.train.ae_dp import ActionExpertDP
from motvla.train.features import cache_features

ROOT = Path(__file__).parents[1]


def _trainer(root, max_steps, **kw):
    kw.setdefault("enable_checkpointing", False)
    return make_trainer(root, max_steps, num_sanity_val_steps=0, **kw)


def _dm(train, val=None, **kw):
    kw = {
        "batch_size": 8,
        "num_workers": 0,
        "samples_per_epoch": 32,
        "obs_horizon": 2,
        "action_horizon": 4,
        **kw,
    }
    return EpisodeDataModule(str(train), None if val is None else str(val), **kw)


SMALL = {"width": 32, "depth": 1, "heads": 2}


# ---------------------------------------------------------------------------------------------- the DiT


def test_action_expert_starts_at_zero_and_respects_the_hde_mask():
    cfg = ActionExpertConfig(action_dim=4, state_dim=6, action_horizon=8, obs_horizon=3, hde_dim=12, num_queries=5,
                             image_size=32, width=32, depth=2, heads=2)  # fmt: skip
    m = ActionExpert(cfg)
    B = 3
    state, rgb = torch.randn(B, 3, 6), torch.randint(0, 255, (B, 3, 32, 32, 3), dtype=torch.uint8)
    hde, mask = torch.randn(B, 5, 12), torch.tensor([[1, 1, 0, 0, 0]] * B, dtype=torch.bool)
    x, k = torch.randn(B, 8, 4), torch.randint(0, 100, (B,))
    assert torch.equal(
        m(x, k, *m.encode_condition(state, rgb, hde, mask)), torch.zeros(B, 8, 4)
    )  # adaLN-Zero
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    y = m(x, k, *m.encode_condition(state, rgb, hde, mask))
    hde2 = hde.clone()
    hde2[:, 2:] = torch.randn(B, 3, 12)  # only masked-out queries change
    assert torch.allclose(m(x, k, *m.encode_condition(state, rgb, hde2, mask)), y, atol=1e-6)
    hde2[:, 0] = torch.randn(B, 12)  # an unmasked query changes
    assert not torch.allclose(m(x, k, *m.encode_condition(state, rgb, hde2, mask)), y, atol=1e-4)
    assert not torch.allclose(m(x, (k + 50) % 100, *m.encode_condition(state, rgb, hde, mask)), y, atol=1e-4)
    # the precomputed conditioning (one encode per chunk) is the same computation as the observation path
    assert torch.allclose(m(x, k, state=state, rgb=rgb, hde=hde, hde_mask=mask), y, atol=1e-6)

    with pytest.raises(ValueError, match="state has shape"):
        m.encode_condition(torch.randn(B, 3, 7), rgb, hde, mask)
    with pytest.raises(ValueError, match="rgb has shape"):
        m.encode_condition(state, rgb[:, :, :16, :16], hde, mask)
    with pytest.raises(ValueError, match="unknown action-expert option"):
        ActionExpertConfig.from_dict({"action_dim": 4, "state_dim": 6, "widht": 3})


# ---------------------------------------------------------------------------------------------- h^DE cache


def test_feature_cache_gives_the_same_conditioning_as_online(data, stage1, tmp_path):
    cache = tmp_path / "cache"
    m = cache_features(stage1, data / "train", cache, progress=False)
    assert m["features"]["num_queries"] == 16 and m["features"]["backbone"]["trained_hash"]
    kw = {"prompt_choice": "first", "resample": False, "samples_per_epoch": None, "shuffle_buffer": 0}
    cached = _dm(cache, use_hde=True, **kw)
    online = _dm(data / "train", **kw)
    cached.setup(), online.setup()
    assert cached.stats == online.stats
    module = ActionExpertDP(backbone_ckpt=str(stage1), hde="online", expert=SMALL)
    module._trainer = type("T", (), {"datamodule": online})()
    module.configure_model()
    n, first = 0, None
    for a, b in zip(cached.train_dataloader(), online.train_dataloader(), strict=True):
        first = a["hde"] if first is None else first
        assert a["key"] == b["key"] and a["t"].tolist() == b["t"].tolist()
        h, mask = module.online_hde(b["frame"], b["task_prompt"], b["robot_state"])
        assert torch.equal(a["hde_mask"], mask)
        # the cache stores float16: equal up to its rounding
        torch.testing.assert_close(a["hde"].float(), h.float(), atol=2e-3, rtol=2e-3)
        if n == 0:  # the backbone's state token reads the frame's robot state: another state, another h^DE
            moved, _ = module.online_hde(b["frame"], b["task_prompt"], b["robot_state"] + 0.5)
            assert not torch.allclose(moved.float(), h.float(), atol=1e-2)
            with pytest.raises(ValueError, match="no robot states were given"):
                module.online_hde(b["frame"], b["task_prompt"])
        n += len(b["key"])
    assert n == sum(len(demo_like_episode(i).state) for i in range(4))
    # a cache from another stage-1 checkpoint is rewritten, not resumed
    other = tmp_path / "other.ckpt"
    ck = torch.load(stage1, weights_only=False)
    k0 = next(iter(ck["state_dict"]))
    ck["state_dict"][k0] = ck["state_dict"][k0] + 1
    torch.save(ck, other)
    m2 = cache_features(other, data / "train", cache, progress=False)
    assert m2["features"]["backbone"]["trained_hash"] != m["features"]["backbone"]["trained_hash"]
    again = _dm(cache, use_hde=True, **kw)
    again.setup()
    assert not torch.equal(next(iter(again.train_dataloader()))["hde"], first)


def test_feature_cache_of_every_paraphrase_gives_each_window_its_own_wordings_hde(data, stage1, tmp_path):
    """``--prompts all``: one h^DE per task prompt paraphrase; a window drawn with a random wording carries that
    wording's h^DE, the online path's for the same prompt (stage 2 varies the language as stage 1 does)."""
    m = cache_features(stage1, data / "train", tmp_path / "all", progress=False, prompts="all")
    assert m["features"]["prompt"] == "all"
    kw = {"resample": False, "samples_per_epoch": None, "shuffle_buffer": 0, "batch_size": 64}
    dm = _dm(tmp_path / "all", use_hde=True, prompt_choice="random", **kw)
    online = _dm(data / "train", **kw)
    dm.setup(), online.setup()
    module = ActionExpertDP(backbone_ckpt=str(stage1), hde="online", expert=SMALL)
    module._trainer = type("T", (), {"datamodule": online})()
    module.configure_model()
    frames = {(b_key, int(t)): (f, s) for b in online.train_dataloader()
              for b_key, t, f, s in zip(b["key"], b["t"], b["frame"], b["robot_state"], strict=True)}  # fmt: skip
    seen = set()
    for a in dm.train_dataloader():
        frame = torch.stack([frames[(k, int(t))][0] for k, t in zip(a["key"], a["t"], strict=True)])
        state = torch.stack([frames[(k, int(t))][1] for k, t in zip(a["key"], a["t"], strict=True)])
        h, _ = module.online_hde(frame, a["task_prompt"], state)
        torch.testing.assert_close(a["hde"].float(), h.float(), atol=2e-3, rtol=2e-3)
        seen |= set(a["task_prompt"])
    assert seen == set(PROMPTS)  # both wordings drawn
    first = _dm(tmp_path / "all", use_hde=True, prompt_choice="first", **kw)
    first.setup()
    b = next(iter(first.train_dataloader()))
    h, _ = module.online_hde(
        torch.stack([frames[(k, int(t))][0] for k, t in zip(b["key"], b["t"], strict=True)]),
        [PROMPTS[1]] * len(b["key"]),
        torch.stack([frames[(k, int(t))][1] for k, t in zip(b["key"], b["t"], strict=True)]),
    )
    assert set(b["task_prompt"]) == {PROMPTS[0]}
    assert not torch.allclose(b["hde"].float(), h.float(), atol=1e-2)  # the other wording's h^DE differs
    with pytest.raises(ValueError, match="prompts must be one of"):
        cache_features(stage1, data / "train", tmp_path / "x", progress=False, prompts="some")


def test_feature_cache_in_bfloat16_is_the_float32_cache_within_bf16_rounding(data, stage1, tmp_path):
    """``dtype="bfloat16"`` halves the backbone's memory: h^DE within bf16 rounding of the float32 cache (bf16 keeps
    8 bits of mantissa, a relative step of 2**-8 = 0.4% per operation; 3% of the largest value bounds what a few
    layers accumulate, and fails a cache that reasoned on other frames or prompts). A rerun in the other dtype
    rewrites the cache instead of resuming it."""
    import json

    def hde(d):
        kw = {"prompt_choice": "first", "resample": False, "samples_per_epoch": None, "shuffle_buffer": 0}
        dm = _dm(d, use_hde=True, **kw)
        dm.setup()
        return torch.cat([b["hde"].float() for b in dm.train_dataloader()])

    m32 = cache_features(stage1, data / "train", tmp_path / "f32", progress=False)
    m16 = cache_features(stage1, data / "train", tmp_path / "bf16", progress=False, dtype="bfloat16")
    assert (m32["features"]["dtype"], m16["features"]["dtype"]) == ("float32", "bfloat16")
    a, b = hde(tmp_path / "f32"), hde(tmp_path / "bf16")
    err = float((a - b).abs().max()) / float(a.abs().max())
    assert 0 < err < 0.03, err
    cache_features(stage1, data / "train", tmp_path / "bf16", progress=False)  # float32 over the bf16 cache
    assert json.loads((tmp_path / "bf16" / ".features-backbone.json").read_text())["dtype"] == "float32"
    assert torch.equal(hde(tmp_path / "bf16"), a)
    with pytest.raises(ValueError, match="dtype must be one of"):
        cache_features(stage1, data / "train", tmp_path / "x", progress=False, dtype="float16")


# ---------------------------------------------------------------------------------------------- fit, resume, checkpoints


def _stage_yaml(tmp_path, data, stage1, max_steps, name="ae_dp.yaml", **model):
    """A shipped stage-2 YAML pointed at tiny data, a tiny expert and a temporary run directory."""
    cfg = yaml.safe_load((ROOT / "stages" / name).read_text())
    t = cfg["trainer"]
    t.update(
        max_steps=max_steps,
        val_check_interval=2,
        limit_val_batches=1,
        logger={
            "class_path": "lightning.pytorch.loggers.CSVLogger",
            "init_args": {"save_dir": str(tmp_path)},
        },
        enable_progress_bar=False,
        default_root_dir=str(tmp_path),
    )
    t["callbacks"] = [c for c in t["callbacks"] if "RolloutEvaluation" not in c["class_path"]]
    t["callbacks"][0]["init_args"].update(dirpath=str(tmp_path / "ckpt"), every_n_train_steps=2)
    d = cfg["data"]["init_args"]
    # the online h^DE path (the shipped file reads a feature cache, covered by the cache test)
    d.update(train=str(data / "train"), val=str(data / "val"), num_workers=0, samples_per_epoch=16, batch_size=4,
             use_hde=False, prompt_choice="random")  # fmt: skip
    cfg["model"]["init_args"]["hde"] = "online"
    init = cfg["model"]["init_args"]
    init.update(backbone_ckpt=str(stage1), total_steps=8, expert={**init.get("expert", {}), **SMALL}, **model)
    path = tmp_path / f"{name}-{max_steps}"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_cli_fit_then_resume_continues_with_ema_and_stats(data, stage1, tmp_path):
    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 2))])
    last = tmp_path / "ckpt" / "last.ckpt"
    ck = torch.load(last, weights_only=False)
    meta = ck["motvla"]
    assert ck["global_step"] == 2 and meta["stage"] == "ae_dp" and meta["hde"] == "online"
    assert not any(k.startswith("backbone.") for k in ck["state_dict"])  # the frozen backbone is referenced
    assert meta["backbone"]["path"] == str(stage1.resolve()) and meta["backbone"]["trained_hash"]
    assert (
        set(meta["normalization"]) == {"state", "extra", "actions"}
        and meta["scheduler"]["num_train_timesteps"] == 100
    )
    assert ck["ema"]["optimization_step"] == 2
    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 4)), "--ckpt_path=last"])
    ck = torch.load(last, weights_only=False)
    assert ck["global_step"] == 4 and ck["ema"]["optimization_step"] == 4


def test_resume_refuses_another_backbone_or_state_layout(data, stage1, tmp_path):
    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 2))])
    last = tmp_path / "ckpt" / "last.ckpt"
    ck = torch.load(last, weights_only=False)
    ck["motvla"]["backbone"]["trained_hash"] = "0" * 64
    torch.save(ck, tmp_path / "other_backbone.ckpt")
    # the run's own model arguments (others are refused before these checks: tests/test_hardening.py)
    hp = {k: v for k, v in ck["hyper_parameters"].items() if not k.startswith("_")}
    module = ActionExpertDP(**hp)
    # the shipped visual file's data (its aux loss reads the privileged poses)
    dm = _dm(data / "train", data / "val", obs_horizon=5, action_horizon=16, state_keys=["state", "extra"],
             aux_keys=["privileged"])  # fmt: skip
    with pytest.raises(ValueError, match="another stage-1 backbone"):
        _trainer(tmp_path, 4).fit(module, datamodule=dm, ckpt_path=tmp_path / "other_backbone.ckpt")
    module = ActionExpertDP(**hp)
    dm = _dm(data / "train", data / "val", obs_horizon=5, action_horizon=16, state_keys=["state", "privileged"],
             aux_keys=["privileged"])  # fmt: skip
    with pytest.raises(ValueError, match="action_expert differs"):
        _trainer(tmp_path, 4).fit(module, datamodule=dm, ckpt_path=last)


def test_missing_stage1_checkpoint_and_mismatched_options_say_what_to_do(data, tmp_path):
    module = ActionExpertDP(backbone_ckpt=str(tmp_path / "nope.ckpt"), expert=SMALL, total_steps=2)
    with pytest.raises(FileNotFoundError, match="train stage 1 first"):
        _trainer(tmp_path, 2).fit(module, datamodule=_dm(data / "train"))
    module = ActionExpertDP(hde="cache", backbone_ckpt=None, expert=SMALL, total_steps=2)
    with pytest.raises(ValueError, match=r"data\.use_hde: true"):
        _trainer(tmp_path, 2).fit(module, datamodule=_dm(data / "train"))
    with pytest.raises(ValueError, match="num_inference_steps"):
        ActionExpertDP(num_inference_steps=0)


def test_policy_from_checkpoint_acts_and_checks_its_inputs(data, stage1, tmp_path):
    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 2))])
    policy = Policy.from_checkpoint(tmp_path / "ckpt" / "last.ckpt", n_action_steps=4, num_inference_steps=3)
    ep = demo_like_episode(7)
    policy.reset()
    assert policy.needs_image()  # the visual variant sees an image window every step
    # it reads the robot state and the image-mode extra (the goal), as the shipped file says, and knows its layout
    assert policy.state_keys == ["state", "extra"] and policy.extra_layout == EXTRA_LAYOUT
    with pytest.raises(ValueError, match="the observation has no 'extra'"):
        policy.act({"state": ep.state[0], "rgb": ep.rgb[0]})
    policy.reset()
    acts = [policy.act({"state": ep.state[t], "extra": ep.extra[t], "rgb": ep.rgb[t]}) for t in range(9)]
    assert all(a.shape == (4,) and np.isfinite(a).all() for a in acts)
    assert len(policy.timings["reason"]) == 3 and len(policy.timings["denoise"]) == 3  # chunks at t = 0, 4, 8
    assert isinstance(policy.reasoning, str)
    with pytest.raises(ValueError, match="observation state has 24 dimensions"):
        policy.act({"state": ep.state[0, :24], "extra": ep.extra[0], "rgb": ep.rgb[0]})
    with pytest.raises(ValueError, match=r"obs\['rgb'\] must be a \(64, 64, 3\) uint8"):
        policy.act({"state": ep.state[0], "extra": ep.extra[0], "rgb": ep.rgb[0, :32]})
    with pytest.raises(ValueError, match="n_action_steps must be"):
        Policy.from_checkpoint(tmp_path / "ckpt" / "last.ckpt", n_action_steps=99)
    assert isinstance(policy.dialogue("What do you see?", ep.rgb[0], max_new_tokens=3), str)  # dialogue mode


def test_policy_loads_and_acts_without_lightning(data, stage1, tmp_path):
    """Inference never imports Lightning: a stage-2 checkpoint (and its stage-1 backbone) and a
    save_pretrained directory load in a fresh process whose sys.modules ends without it."""
    import json
    import subprocess
    import sys

    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 2))])
    ckpt = tmp_path / "ckpt" / "last.ckpt"
    ep = demo_like_episode(7)
    np.savez(tmp_path / "obs.npz", state=ep.state[0], extra=ep.extra[0], rgb=ep.rgb[0])
    policy = Policy.from_checkpoint(ckpt, n_action_steps=4, num_inference_steps=3)
    want = policy.act({"state": ep.state[0], "extra": ep.extra[0], "rgb": ep.rgb[0]})
    policy.backbone.save_pretrained(tmp_path / "export")
    code = f"""
import json, sys
import numpy as np
from motvla import MoTVLA
from motvla.inference.policy import Policy
obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
p = Policy.from_checkpoint({str(ckpt)!r}, n_action_steps=4, num_inference_steps=3)
a = p.act(obs)
m = MoTVLA.from_pretrained({str(tmp_path / "export")!r})
print(json.dumps({{"action": a.tolist(), "lightning": sorted(k for k in sys.modules if "lightning" in k)}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["lightning"] == []
    np.testing.assert_allclose(got["action"], want, atol=1e-5)  # the same policy as the in-process one


@pytest.mark.slow
def test_overfits_a_few_episodes(data, tmp_path):
    """On 4 short episodes with privileged state, open-loop DDIM-10 samples of the EMA policy approach the demos.

    Threshold: the untrained policy's chunks are noise pushed through the sampler (MSE ~1.5 in the normalised
    [-1, 1] units, more than the actions' own variance of ~0.5: worse than predicting their mean). We require
    MSE < 0.05, a tenth of that variance (rms error ~0.2, a tenth of the action range): the chunk follows the
    demo. Measured here: ~0.7 up to step ~600 (the conditioning is not used yet), then 0.09 at 800, 0.027 at
    1000, 0.007 at 1500.
    """
    torch.manual_seed(0)
    dm = _dm(data / "train", data / "train", use_rgb=False, state_keys=["state", "privileged"], batch_size=16,
             samples_per_epoch=16 * 50, action_horizon=8)  # fmt: skip
    module = ActionExpertDP(
        hde="none", backbone_ckpt=None, expert={"use_images": False, "width": 64, "depth": 2, "heads": 4},
        lr=2e-3, warmup_steps=20, ema_decay=0.99, total_steps=1200, num_inference_steps=10,
    )  # fmt: skip
    dm.setup()
    module._trainer = type("T", (), {"datamodule": dm})()
    module.configure_model()
    val = next(iter(dm.val_dataloader()))
    before = float(module.open_loop_mse(val, module.ema_expert(), torch.Generator().manual_seed(0)))
    module._trainer = None
    _trainer(tmp_path, 1200, limit_val_batches=0).fit(module, datamodule=dm)
    after = float(module.open_loop_mse(val, module.ema_expert(), torch.Generator().manual_seed(0)))
    var = float(val["actions"].var())
    assert before > var, (before, var)
    assert after < 0.05 < 0.1 * var, (before, after, var)


@pytest.mark.sim
def test_motvla_evaluate_runs_a_checkpoint_on_maniskill(data, stage1, tmp_path, capsys):
    import json

    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 2))])
    out = tmp_path / "eval"
    main(["evaluate", str(tmp_path / "ckpt" / "last.ckpt"), "--episodes", "2", "--max-steps", "6",
          "--num-inference-steps", "2", "--videos", "1", "--out", str(out)])  # fmt: skip
    printed = capsys.readouterr().out
    assert "PickCube-v1" in printed and "success_once" in printed
    res = json.loads((out / "results.json").read_text())[0]
    assert res["episodes"] == 2 and res["errors"] == 0 and res["env_steps"] == 12
    assert [e["seed"] for e in res["per_episode"]] == [1_000_000, 1_000_001]
    assert (out / "PickCube-v1-0.mp4").stat().st_size > 0


@pytest.mark.sim
def test_motvla_evaluate_takes_several_checkpoints_on_the_same_seeds(data, stage1, tmp_path, capsys):
    main(["fit", "--config", str(_stage_yaml(tmp_path, data, stage1, 4))])
    ckpts = [str(tmp_path / "ckpt" / n) for n in ("step000002.ckpt", "last.ckpt", "step000004.ckpt")]
    out = tmp_path / "eval"
    main(["evaluate", f"[{', '.join(ckpts)}]", "--episodes", "2", "--max-steps", "4", "--num-inference-steps", "2",
          "--videos", "1", "--out", str(out)])  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert [r["checkpoint"] for r in res] == ckpts
    assert all([e["seed"] for e in r["per_episode"]] == [1_000_000, 1_000_001] for r in res)
    # last.ckpt is step 4's: the same policy on the same seeds plays the same episodes
    strip = [[{k: v for k, v in e.items() if k != "seconds"} for e in r["per_episode"]] for r in res]
    assert strip[1] == strip[2]
    assert (out / "0-PickCube-v1-0.mp4").stat().st_size > 0 and (out / "2-PickCube-v1-0.mp4").exists()
    from motvla.cli.evaluate import evaluate

    with pytest.raises(FileNotFoundError, match=r"no stage-2 checkpoint at .*nope\.ckpt"):  # before any runs
        evaluate([ckpts[0], str(tmp_path / "nope.ckpt")], episodes=1)


def test_cli_test_and_predict_on_the_held_out_episodes(data, stage1, tmp_path):
    """`motvla test` logs the open-loop action error on the held-out episodes; `motvla predict` writes one action
    chunk per held-out window, in the environment's units, beside the demonstration's."""
    import json

    cfg = _stage_yaml(tmp_path, data, stage1, 2)
    main(["fit", "--config", str(cfg)])
    last = str(tmp_path / "ckpt" / "last.ckpt")
    main(["test", "--config", str(cfg), "--ckpt_path", last])
    header = {c for f in tmp_path.rglob("metrics.csv") for c in f.read_text().splitlines()[0].split(",")}
    assert {"test/loss", "test/action_mse"} <= header
    main(["predict", "--config", str(cfg), "--ckpt_path", last])
    recs = [json.loads(x) for x in (tmp_path / "predictions.jsonl").read_text().splitlines()]
    assert len(recs) == 2 * 12  # the 2 held-out episodes of 12 frames, every window once
    assert {(r["key"], r["t"]) for r in recs} == {(f"demo-{i:03d}", t) for i in (100, 101) for t in range(12)}
    r = recs[0]
    assert np.asarray(r["actions"]).shape == (16, 4) and np.isfinite(r["actions"]).all()
    ep = demo_like_episode(int(r["key"][-3:]))
    np.testing.assert_allclose(r["demo_actions"], ep.actions[r["t"] : r["t"] + 16], atol=1e-4)  # env units


def test_a_non_finite_loss_stops_training_and_keeps_the_checkpoint(data, tmp_path):
    """A NaN loss ends the run with an error before the optimiser step; the checkpoint written before it is
    untouched and finite (it used to be overwritten with NaN weights)."""
    module = ActionExpertDP(
        hde="none", backbone_ckpt=None, expert={**SMALL, "use_images": False}, total_steps=8
    )
    dm = _dm(data / "train", use_rgb=False)
    real = module._loss
    calls = []

    def poisoned(batch, generator=None):
        calls.append(1)
        loss, aux = real(batch, generator)
        return (loss * float("nan") if len(calls) == 3 else loss), aux

    module._loss = poisoned
    from lightning.pytorch.callbacks import ModelCheckpoint

    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", every_n_train_steps=1, save_last=True)
    with pytest.raises(FloatingPointError, match=r"training loss is nan at step 2 \(batch samples \['demo-"):
        _trainer(tmp_path, 8, enable_checkpointing=True, callbacks=[ckpt], limit_val_batches=0).fit(
            module, datamodule=dm
        )
    last = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)
    assert last["global_step"] == 2
    assert all(torch.isfinite(v).all() for v in last["state_dict"].values() if v.is_floating_point())


def test_sharded_ema_follows_diffusers_ema_model():
    """ShardedEMA keeps diffusers' EMAModel schedule (use_ema_warmup): the same averages after 30 noisy updates,
    and the whole-tensor state it checkpoints resumes to the same averages."""
    from diffusers.training_utils import EMAModel

    from motvla.model.ema import ShardedEMA

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 5), torch.nn.Linear(5, 3))
    ours = ShardedEMA(net, decay=0.99, power=0.75)
    theirs = EMAModel(net.parameters(), decay=0.99, use_ema_warmup=True, power=0.75)
    for _ in range(30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        ours.step()
        theirs.step(net.parameters())
    for (name, got), want in zip(ours.full_state().items(), theirs.shadow_params, strict=True):
        torch.testing.assert_close(got, want, msg=name)
    # the averages are not the live weights (a schedule that copied them would pass the comparison above only
    # if EMAModel copied too)
    assert not torch.allclose(ours.full_state()["0.weight"], net[0].weight)
    again = ShardedEMA(net, decay=0.99, power=0.75)
    again.load_full_state(ours.full_state(), ours.optimization_step)
    with torch.no_grad():
        net[0].weight.add_(1.0)
    again.step()
    ours.step()
    torch.testing.assert_close(again.full_state()["0.weight"], ours.full_state()["0.weight"])


def test_feature_cache_shared_by_processes_is_the_one_process_cache(stage1, tmp_path):
    """`motvla data cache-features` launched as 2 processes (torchrun's RANK / WORLD_SIZE): each writes every
    other shard, rank 0 waits and writes the manifest; every file is byte for byte the one-process cache."""
    import os
    import subprocess
    import sys

    _episodes(tmp_path / "episodes", 6)  # 3 shards of 2 episodes: rank 0 writes 2, rank 1 writes 1
    one = cache_features(stage1, tmp_path / "episodes", tmp_path / "one", progress=False)
    argv = [sys.executable, "-m", "motvla.cli", "data", "cache-features", "--ckpt", str(stage1),
            "--episodes", str(tmp_path / "episodes"), "--out", str(tmp_path / "two")]  # fmt: skip
    procs = []
    for r in (1, 0):  # rank 1 first: rank 0 must wait for it, not race it
        env = {**os.environ, "RANK": str(r), "WORLD_SIZE": "2"}
        procs.append(
            subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        )
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    assert "this part of" in outs[0][0]
    names = sorted(f.name for f in (tmp_path / "one").glob("*.tar"))
    assert len(names) == 3 and names == sorted(f.name for f in (tmp_path / "two").glob("*.tar"))
    for n in names:
        assert (tmp_path / "one" / n).read_bytes() == (tmp_path / "two" / n).read_bytes(), n
    two = json.loads((tmp_path / "two" / "manifest.json").read_text())
    assert two == one


def test_the_dp_baseline_file_differs_from_motvlas_only_in_the_reasoning_conditioning():
    """stages/ae_dp_privileged_dp.yaml is the paper's DP column of stages/ae_dp_privileged.yaml: the same budget,
    expert, schedule and data, without h^DE (no backbone, the demos read directly)."""
    import yaml
    from tests.test_de_sft import ROOT

    a = yaml.safe_load((ROOT / "stages" / "ae_dp_privileged.yaml").read_text())
    b = yaml.safe_load((ROOT / "stages" / "ae_dp_privileged_dp.yaml").read_text())
    text = yaml.safe_dump(b)
    assert "runs/ae_dp_privileged/" not in text and "runs/features" not in text  # its own run dir, no cache
    a = flat(yaml.safe_load(yaml.safe_dump(a).replace("runs/ae_dp_privileged", "runs/ae_dp_privileged_dp")))
    b = flat(b)
    differ = {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
    assert differ == {"model.init_args.backbone_ckpt", "model.init_args.hde", "data.init_args.train",
                      "data.init_args.val", "data.init_args.use_hde", "trainer.logger.init_args.job_type"}, differ  # fmt: skip
    assert b["model.init_args.hde"] == "none" and b["data.init_args.use_hde"] is False
