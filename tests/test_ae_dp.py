"""Stage 2 (action-expert diffusion policy): the DiT, fit + resume, the Policy, overfitting (the h^DE feature cache:
tests/test_feature_cache.py)."""

import json

import numpy as np
import pytest
import torch

from conftest import flat
from helpers.artifacts import EXTRA_LAYOUT, demo_like_episode
from helpers.stages import ROOT, TINY_EXPERT, stage2_datamodule, stage2_trainer, stage2_yaml
from motvla.cli import main
from motvla.inference.policy import Policy
from motvla.model.action_expert import ActionExpert, ActionExpertConfig
from motvla.train.ae_dp import ActionExpertDP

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


# ---------------------------------------------------------------------------------------------- fit, resume, checkpoints


def test_cli_fit_then_resume_continues_with_ema_and_stats(data, stage1, tmp_path):
    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 2))])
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
    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 4)), "--ckpt_path=last"])
    ck = torch.load(last, weights_only=False)
    assert ck["global_step"] == 4 and ck["ema"]["optimization_step"] == 4


def test_resume_refuses_another_backbone_or_state_layout(data, stage1, tmp_path):
    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 2))])
    last = tmp_path / "ckpt" / "last.ckpt"
    ck = torch.load(last, weights_only=False)
    ck["motvla"]["backbone"]["trained_hash"] = "0" * 64
    torch.save(ck, tmp_path / "other_backbone.ckpt")
    # the run's own model arguments (others are refused before these checks: tests/test_hardening.py)
    hp = {k: v for k, v in ck["hyper_parameters"].items() if not k.startswith("_")}
    module = ActionExpertDP(**hp)
    # the shipped visual file's data (its aux loss reads the privileged poses)
    dm = stage2_datamodule(data / "train", data / "val", obs_horizon=5, action_horizon=16, state_keys=["state", "extra"],
             aux_keys=["privileged"])  # fmt: skip
    with pytest.raises(ValueError, match="another stage-1 backbone"):
        stage2_trainer(tmp_path, 4).fit(module, datamodule=dm, ckpt_path=tmp_path / "other_backbone.ckpt")
    module = ActionExpertDP(**hp)
    dm = stage2_datamodule(data / "train", data / "val", obs_horizon=5, action_horizon=16, state_keys=["state", "privileged"],
             aux_keys=["privileged"])  # fmt: skip
    with pytest.raises(ValueError, match="action_expert differs"):
        stage2_trainer(tmp_path, 4).fit(module, datamodule=dm, ckpt_path=last)


def test_missing_stage1_checkpoint_and_mismatched_options_say_what_to_do(data, tmp_path):
    module = ActionExpertDP(backbone_ckpt=str(tmp_path / "nope.ckpt"), expert=TINY_EXPERT, total_steps=2)
    with pytest.raises(FileNotFoundError, match="train stage 1 first"):
        stage2_trainer(tmp_path, 2).fit(module, datamodule=stage2_datamodule(data / "train"))
    module = ActionExpertDP(hde="cache", backbone_ckpt=None, expert=TINY_EXPERT, total_steps=2)
    with pytest.raises(ValueError, match=r"data\.use_hde: true"):
        stage2_trainer(tmp_path, 2).fit(module, datamodule=stage2_datamodule(data / "train"))
    with pytest.raises(ValueError, match="num_inference_steps"):
        ActionExpertDP(num_inference_steps=0)


def test_policy_from_checkpoint_acts_and_checks_its_inputs(data, stage1, tmp_path):
    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 2))])
    policy = Policy.from_checkpoint(tmp_path / "ckpt" / "last.ckpt", n_action_steps=4, num_inference_steps=3)
    ep = demo_like_episode(7)
    policy.reset()
    assert policy.needs_image()  # the visual variant sees an image window every step
    # it reads the robot state and the image-mode extra (the goal), as the shipped file says, and knows its layout
    assert policy.spec.state_keys == ("state", "extra") and policy.spec.extra_layout == EXTRA_LAYOUT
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

    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 2))])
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
    dm = stage2_datamodule(data / "train", data / "train", use_rgb=False, state_keys=["state", "privileged"], batch_size=16,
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
    stage2_trainer(tmp_path, 1200, limit_val_batches=0).fit(module, datamodule=dm)
    after = float(module.open_loop_mse(val, module.ema_expert(), torch.Generator().manual_seed(0)))
    var = float(val["actions"].var())
    assert before > var, (before, var)
    assert after < 0.05 < 0.1 * var, (before, after, var)


@pytest.mark.sim
def test_motvla_evaluate_runs_a_checkpoint_on_maniskill(data, stage1, tmp_path, capsys):
    import json

    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 2))])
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
    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 4))])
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

    cfg = stage2_yaml(tmp_path, data, stage1, 2)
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
        hde="none", backbone_ckpt=None, expert={**TINY_EXPERT, "use_images": False}, total_steps=8
    )
    dm = stage2_datamodule(data / "train", use_rgb=False)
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
        stage2_trainer(tmp_path, 8, enable_checkpointing=True, callbacks=[ckpt], limit_val_batches=0).fit(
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


def test_the_dp_baseline_file_differs_from_motvlas_only_in_the_reasoning_conditioning():
    """stages/ae_dp_privileged_dp.yaml is the paper's DP column of stages/ae_dp_privileged.yaml: the same budget,
    expert, schedule and data, without h^DE (no backbone, the demos read directly)."""
    import yaml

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
