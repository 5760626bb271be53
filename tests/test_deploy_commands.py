"""``motvla chat`` (dialogue mode, streamed, multi-turn, the context checked) and ``motvla act`` (one action chunk from a
frame and a state) on the debug preset, against the model's own calls."""

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image

from motvla import MoTVLA
from motvla.cli.chat import Chat, chat
from motvla.cli.deploy import act


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MoTVLA.from_preset("debug").eval()


def _frame(model, seed=0):
    s = model.config.vision.image_size
    return np.random.default_rng(seed).integers(0, 255, (s, s, 3), np.uint8)


def test_chat_streams_each_answer_and_keeps_the_conversation(model):
    c = Chat(model, max_new_tokens=8)
    pieces = []
    img = _frame(model)
    a1 = c.say("What is on the table?", image=img, stream=pieces.append)
    assert "".join(pieces) == a1 and len(pieces) >= 1
    conv = [{"role": "user", "content": "<image>What is on the table?"}]
    assert a1 == model.slow_reason(conv, [img], max_new_tokens=8).text[0]  # streaming changes nothing
    a2 = c.say("And the red one?")
    conv += [{"role": "assistant", "content": a1}, {"role": "user", "content": "And the red one?"}]
    assert (
        a2 == model.slow_reason(conv, [img], max_new_tokens=8).text[0]
    )  # the earlier turns are in the context
    assert [m["role"] for m in c.messages] == ["user", "assistant", "user", "assistant"]
    n = c.tokens()
    c.max_new_tokens = model.config.max_position_embeddings  # the next turn cannot fit
    with pytest.raises(ValueError, match=r"longer than the context.*/reset starts a new one"):
        c.say("Once more?")
    assert len(c.messages) == 4 and c.tokens() == n  # the refused turn left nothing behind
    c.reset()
    assert c.messages == [] and c.images == []


def test_the_chat_command_reads_turns_and_commands(model, monkeypatch, capsys, tmp_path):
    s = model.config.vision.image_size
    Image.fromarray(_frame(model)).save(tmp_path / "f.png")
    Image.fromarray(np.zeros((s + 4, s, 3), np.uint8)).save(tmp_path / "wrong.png")
    lines = ["/image " + str(tmp_path / "wrong.png"), "/image " + str(tmp_path / "f.png"), "hello", "/tokens",
             "/reset", "/image nowhere.png", "/exit"]  # fmt: skip
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(lines) + "\n"))
    monkeypatch.setattr("motvla.cli.chat._chat_model", lambda *args: model)
    chat(max_new_tokens=4)
    out = capsys.readouterr().out
    assert f"the vision encoder takes {s}x{s}: pass --resize true" in out
    assert "[image attached to the next message]" in out and "motvla> " in out
    assert "[new conversation]" in out and "no image file at nowhere.png" in out
    assert f" tokens of {model.config.max_position_embeddings}]" in out


def _served_policy(model, tmp_path):
    from motvla.inference.export import save_policy
    from motvla.inference.policy import Policy
    from motvla.model.action_expert import ActionExpert, ActionExpertConfig

    torch.manual_seed(0)
    cfg = ActionExpertConfig(action_dim=4, state_dim=5, action_horizon=6, obs_horizon=2, use_images=False,
                             width=32, depth=1, heads=2, hde_dim=model.config.hidden_size)  # fmt: skip
    expert = ActionExpert(cfg)
    with torch.no_grad():
        for p in expert.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    stats = lambda d: {"min": [-1.0] * d, "max": [1.0] * d, "mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    policy = Policy.build(expert, scheduler={"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                                              "prediction_type": "epsilon", "clip_sample": True},
                    normalization={"state": stats(3), "privileged": stats(2), "actions": stats(4)},
                    state_keys=["state", "privileged"], backbone=model, hde="online",
                    task_prompts=["Pick up the red cube."], image_size=model.config.vision.image_size,
                    num_inference_steps=2, n_action_steps=3)  # fmt: skip
    return policy, save_policy(policy, tmp_path / "policy")


def test_act_prints_the_reasoning_and_the_chunk(model, tmp_path, capsys):
    policy, d = _served_policy(model, tmp_path)
    frame = _frame(model, 1)
    Image.fromarray(frame).save(tmp_path / "f.png")
    np.save(tmp_path / "p.npy", np.array([0.1, -0.2], np.float32))
    out = act(str(d), image=str(tmp_path / "f.png"), state="-0.1,0.2,0.3", obs={"privileged": str(tmp_path / "p.npy")},
              prompt="Pick up the blue cube.", json=True)  # fmt: skip
    local = policy.fork()
    local.reset(task_prompt="Pick up the blue cube.", seed=0)
    a = local.act({"state": np.array([-0.1, 0.2, 0.3], np.float32), "privileged": np.array([0.1, -0.2], np.float32),
                   "rgb": frame})  # fmt: skip
    np.testing.assert_allclose(out["action"], a, rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(out["chunk"]), local.last_chunk, rtol=0, atol=0)
    assert out["reasoning"] == local.reasoning and isinstance(out["reasoning"], str)
    assert json.loads(capsys.readouterr().out)["prompt"] == "Pick up the blue cube."
    act(str(d), image=str(tmp_path / "f.png"), state="-0.1,0.2,0.3", obs={"privileged": "0.1,-0.2"})
    text = capsys.readouterr().out
    assert "reasoning: " in text and "chunk (6 x 4" in text and "the first 3 are executed" in text
    with pytest.raises(ValueError, match=r"reads 'privileged' \(2 values\): pass --obs"):
        act(str(d), image=str(tmp_path / "f.png"), state="0,0,0")
    with pytest.raises(ValueError, match="needs a camera frame"):
        act(str(d), state="0,0,0", obs={"privileged": "0,0"})
    with pytest.raises(ValueError, match="state has 2 dimensions but the normalisation statistics have 3"):
        act(str(d), image=str(tmp_path / "f.png"), state="0,0", obs={"privileged": "0,0"})
    with pytest.raises(ValueError, match="it has no \\['gripper'\\]"):
        act(str(d), image=str(tmp_path / "f.png"), state="0,0,0", obs={"privileged": "0,0", "gripper": "1"})


def test_bench_times_every_path_of_the_protocol(tmp_path, capsys):
    from motvla.cli.deploy import bench

    r = bench(preset="debug", iters=3, warmup=1, schedulers=["ddim:2", "ddpm:3"], dtype="fp32",
              out=str(tmp_path / "b.json"))  # fmt: skip
    t = r["timings"]
    assert set(t) == {"prefill", "fast", "slow", "denoise ddim 2", "denoise ddpm 3", "plan", "act"}
    for s in t.values():
        assert 0 < s["p50_ms"] <= s["p90_ms"] <= s["p99_ms"]
    assert t["fast"]["n"] == 3 and t["act"]["n"] == 3 * r["n_action_steps"]  # whole chunks of steps
    # 16 decoding steps after the prefill cost more than the one forward of fast reasoning
    assert t["slow"]["p50_ms"] > t["fast"]["p50_ms"] and r["fast_hz_over_slow_hz"] > 1
    assert r["action_hz"] > 0 and json.loads((tmp_path / "b.json").read_text())["timings"]["act"]["n"] == 24
    out = capsys.readouterr().out
    assert "MoTVLA-14B 9 Hz (H100)" in out and "denoise ddpm 3" in out
    with pytest.raises(ValueError, match="ddim:<steps> or ddpm:<steps>"):
        bench(preset="debug", schedulers=["euler:4"])
