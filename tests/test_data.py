"""Shard formats and writers: round trips, deterministic and resumable writing, conversions, statistics,
robot states and the demo writer (loaders: tests/test_data_loaders.py; bad data and the decoding fast paths:
tests/test_data_decoding.py)."""

import io
import os

import numpy as np
import pytest
import torch
from PIL import Image

from helpers.episodes import stack_cube_episode, write_stack_cube_episodes
from helpers.shards import raw_samples, write_procedural_set
from motvla.data import (
    BadSample,
    Episode,
    Skip,
    Source,
    VQADataModule,
    VQASample,
    load_manifest,
    write_shards,
)
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT
from motvla.data.procedural import procedural_sample
from motvla.data.vqa import VQAEncoder


def test_vqa_round_trip(tmp_path):
    s = VQASample(
        key="k1",
        prompt="<image> What colour is the cube?",
        answer="Red.",
        source="unit",
        mode="fast",
        images=[np.random.default_rng(0).integers(0, 255, (16, 24, 3), dtype=np.uint8)],
        conversation=[{"role": "user", "content": "Hi"}, {"role": "assistant", "content": "Hello."}],
    )
    m = write_shards(tmp_path, lambda i: s, 1, fmt=VQA_FORMAT, progress=False)
    assert m["num_samples"] == 1 and m["sources"] == {"unit": 1} and m["modes"] == {"fast": 1}
    back = VQASample.from_wds(raw_samples(tmp_path)[0])
    assert back.prompt == s.prompt and back.answer == s.answer and back.conversation == s.conversation
    assert np.array_equal(back.images[0], s.images[0])  # PNG is lossless


def test_episode_round_trip(tmp_path):
    ep = stack_cube_episode(3, hde=True)
    ep.extra = np.random.default_rng(0).normal(size=(len(ep.state), 11)).astype(np.float32)
    write_shards(tmp_path, lambda i: ep, 1, fmt=EPISODE_FORMAT, progress=False)
    back = Episode.from_wds(raw_samples(tmp_path)[0])
    for k in ("rgb", "state", "actions", "step", "hde", "hde_mask", "extra"):
        assert np.array_equal(getattr(back, k), getattr(ep, k)), k
    ep.extra = ep.extra[:-1]
    with pytest.raises(BadSample, match="extra must be"):
        ep.validate()
    ep.extra = np.full((len(ep.state), 2), np.inf, np.float32)
    with pytest.raises(BadSample, match="extra"):
        ep.validate()
    assert back.step_texts == ep.step_texts and back.seed == ep.seed and back.env_id == "StackCube-v1"
    # a cache of every paraphrase: (P, T, Q, D), P = the episode's task prompts
    P = len(ep.task_prompts)
    ep.extra = None
    ep.hde, ep.hde_mask = np.stack([back.hde] * P), np.stack([back.hde_mask] * P)
    write_shards(tmp_path / "per_prompt", lambda i: ep, 1, fmt=EPISODE_FORMAT, progress=False)
    assert Episode.from_wds(raw_samples(tmp_path / "per_prompt")[0]).hde.shape == (P, *back.hde.shape)
    ep.hde, ep.hde_mask = ep.hde[:1], ep.hde_mask[:1]  # one of the two wordings' h^DE only
    with pytest.raises(BadSample, match=r"or \(P=2, T, Q, D\)"):
        ep.validate()


class Crash(Exception):
    pass


def test_writer_is_deterministic_and_resumes(tmp_path):
    write_procedural_set(tmp_path / "a", n=40)
    calls = []
    crashed = []

    def make(i):
        calls.append(i)
        if i == 25 and not crashed:
            crashed.append(i)
            raise Crash  # the first run dies in shard 3
        return procedural_sample(i, image_size=32)

    with pytest.raises(Crash):
        write_shards(
            tmp_path / "b", make, 40, fmt=VQA_FORMAT, prefix="p-train", samples_per_shard=8, progress=False
        )
    assert not (tmp_path / "b" / "manifest.json").exists()
    calls.clear()
    write_shards(
        tmp_path / "b", make, 40, fmt=VQA_FORMAT, prefix="p-train", samples_per_shard=8, progress=False
    )
    assert min(calls) == 24  # shards 0-2 were complete and not rewritten
    for name in sorted(os.listdir(tmp_path / "a")):
        if name.endswith(".tar"):
            assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_resume_rewrites_shards_written_with_other_settings(tmp_path):
    calls = []

    def make(i, size):
        calls.append(i)
        return procedural_sample(i, image_size=size)

    def write(size):
        calls.clear()
        return write_shards(
            tmp_path, lambda i: make(i, size), 16, fmt=VQA_FORMAT, samples_per_shard=8,
            extra={"image_size": size}, progress=False,
        )  # fmt: skip

    write(32)
    before = (tmp_path / "shard-000000.tar").read_bytes()
    write(32)
    assert calls == []  # same settings: every shard is reused
    m = write(16)  # e.g. another camera: the old shards are stale
    assert calls == list(range(16)) and m["image_size"] == 16
    assert (tmp_path / "shard-000000.tar").read_bytes() != before


def test_procedural_splits_are_disjoint_and_varied():
    train = {procedural_sample(i, split="train").images[0].tobytes() for i in range(50)}
    val = {procedural_sample(i, split="val").images[0].tobytes() for i in range(50)}
    assert not train & val and len(train) == 50
    modes = {procedural_sample(i).mode for i in range(60)}
    assert modes == {"fast", "slow"}


def test_llava_conversion_filters_long_answers(tmp_path, tokenizer):
    from motvla.data.llava import llava_maker

    Image.fromarray(np.zeros((20, 20, 3), np.uint8)).save(tmp_path / "a.png")
    items = [
        {"id": 0, "image": "a.png", "conversations": [{"from": "human", "value": "<image>\nWhat?"}, {"from": "gpt", "value": "A square."}]},
        {"id": 1, "image": "a.png", "conversations": [{"from": "human", "value": "<image>\nDescribe."}, {"from": "gpt", "value": "word " * 40}]},
        {"id": 2, "image": "missing.png", "conversations": [{"from": "human", "value": "<image>\nQ"}, {"from": "gpt", "value": "A"}]},
        {"id": 3, "conversations": [{"from": "human", "value": "Hi"}]},
        {"id": 4, "conversations": [{"from": "human", "value": "Hi"}, {"from": "gpt", "value": "Hello."}, {"from": "human", "value": "Name?"}, {"from": "gpt", "value": "MoTVLA."}]},
    ]  # fmt: skip
    make = llava_maker(items, tmp_path, tokenizer, max_answer_tokens=16, long_answers="drop")
    m = write_shards(tmp_path / "out", make, len(items), fmt=VQA_FORMAT, progress=False)
    assert m["num_samples"] == 2 and m["modes"] == {"fast": 2}
    assert m["filtered"] == {
        "answer longer than 16 tokens": 1,
        "image file not found": 1,
        "no conversation (needs at least one human and one gpt turn)": 1,
    }
    multi = make(4)
    assert multi.prompt == "Name?" and multi.conversation[1] == {"role": "assistant", "content": "Hello."}
    assert llava_maker(items, tmp_path, tokenizer, long_answers="slow")(1).mode == "slow"
    assert isinstance(make(2), Skip)


def test_stats_and_normaliser(tmp_path):
    write_stack_cube_episodes(tmp_path, n=4)
    stats = load_manifest(tmp_path)["stats"]
    allstate = np.concatenate([stack_cube_episode(i).state for i in range(4)])
    assert np.allclose(stats["state"]["min"], allstate.min(0), atol=1e-6)
    assert np.allclose(stats["state"]["mean"], allstate.mean(0), atol=1e-5)
    assert stats["num_frames"] == len(allstate)
    from motvla.data import Normalizer

    n = Normalizer(stats["state"])
    assert np.allclose(n.unnormalize(n.normalize(allstate)), allstate, atol=1e-5)
    with pytest.raises(ValueError, match="has 6 dimensions but the normalisation statistics have 7"):
        n.normalize(np.zeros((2, 6)))
    const = Normalizer({"min": [1.0], "max": [1.0]})  # a constant dim maps to 0, not inf
    assert np.allclose(const.normalize(np.ones((3, 1))), 0, atol=1e-5)


def test_rollout_refuses_a_policy_trained_on_another_camera():
    from types import SimpleNamespace

    from motvla.sim.env import camera_record
    from motvla.sim.rollout import ScriptedSpec, rollout

    def never(*a, **k):
        raise AssertionError("the environment must not be built")

    old = {"eye": [0.3, 0.0, 0.6], "target": [-0.1, 0.0, 0.1], "fov": 1.5708}
    policy = SimpleNamespace(
        spec=ScriptedSpec(camera=old, env_id="PickCube-v1", image_size=64), reasoning=None, choices=()
    )
    with pytest.raises(
        ValueError, match=r"trained on PickCube-v1 frames from the camera .* regenerate the demos"
    ):
        rollout(policy, "PickCube-v1", [1_000_000], make=never)
    assert camera_record("PickCube-v1") != old


# ---------------------------------------------------------------------------------------------- robot states


def _state_set(path, n=16, dim=5, stats=None, every=2):
    """Procedural VQA samples, every ``every``-th with a robot state; ``stats`` go into the manifest."""

    def make(i):
        s = procedural_sample(i, image_size=32)
        if i % every == 0:
            s.state = np.arange(dim, dtype=np.float32) + i
        return s

    return write_shards(
        path, make, n, fmt=VQA_FORMAT, samples_per_shard=8, progress=False, extra={"state_stats": stats}
    )


def test_vqa_state_round_trip_and_bad_states():
    s = procedural_sample(0, image_size=32)
    s.state = np.linspace(-1, 1, 7, dtype=np.float64)
    back = VQASample.from_wds({"__key__": "k", **s.to_wds()})
    assert back.state.dtype == np.float32 and np.array_equal(back.state, s.state.astype(np.float32))
    assert VQASample.from_wds({"__key__": "k", **procedural_sample(1).to_wds()}).state is None
    raw = {"__key__": "k", **s.to_wds()}
    buf = io.BytesIO()
    np.save(buf, np.zeros((2, 7), np.float32))
    raw["state.npy"] = buf.getvalue()
    with pytest.raises(BadSample, match="1-D float array"):
        VQASample.from_wds(raw)
    np.save(buf := io.BytesIO(), np.array([0.0, np.nan], np.float32))
    raw["state.npy"] = buf.getvalue()
    with pytest.raises(BadSample, match="NaN or inf"):
        VQASample.from_wds(raw)


def test_vqa_batches_carry_robot_states_and_their_statistics(tmp_path):
    _state_set(tmp_path / "a", stats={"min": [0, 0, 0, 0, 0], "max": [1, 2, 3, 4, 5]})
    _state_set(tmp_path / "b", stats={"min": [-1, 1, 1, 1, 1], "max": [0, 9, 1, 1, 1]})
    write_procedural_set(tmp_path / "plain", n=8)
    kw = {
        "batch_size": 16,
        "num_workers": 0,
        "resample": False,
        "samples_per_epoch": None,
        "shuffle_buffer": 0,
    }
    dm = VQADataModule(train=[Source(str(tmp_path / "a"))], state_dim=5, **kw)
    dm.setup()
    b = next(iter(dm.train_dataloader()))
    idx = [int(k.rsplit("-", 1)[-1]) for k in b["key"]]
    assert b["state"].shape == (16, 5) and b["state"].dtype == torch.float32
    for row, i in enumerate(idx):
        assert bool(b["has_state"][row]) == (i % 2 == 0)
        want = torch.arange(5.0) + i if i % 2 == 0 else torch.zeros(5)
        assert torch.equal(b["state"][row], want)
    both = VQADataModule(
        train=[Source(str(tmp_path / "a")), Source(f"{tmp_path / 'b'}/*.tar")], state_dim=5, **kw
    )
    assert both.state_stats() == {"min": [-1, 0, 0, 0, 0], "max": [1, 9, 3, 4, 5]}
    assert VQADataModule(train=[Source(str(tmp_path / "plain"))], **kw).state_stats() is None
    # without state_dim the states stay out of the batches
    off = VQADataModule(train=[Source(str(tmp_path / "a"))], **kw)
    off.setup()
    assert next(iter(off.train_dataloader()))["state"] is None
    # a state of another width is a bad sample that names the setting
    enc = VQAEncoder(
        dm.tokenizer, image_size=32, num_image_tokens=16, num_queries=16, max_tokens=512, state_dim=4
    )
    with pytest.raises(BadSample, match="state_dim=4"):
        enc(raw_samples(tmp_path / "a")[0])
    _state_set(tmp_path / "c", dim=3, stats={"min": [0] * 3, "max": [1] * 3})
    mixed = VQADataModule(train=[Source(str(tmp_path / "a")), Source(str(tmp_path / "c"))], state_dim=5, **kw)
    with pytest.raises(ValueError, match="different widths"):
        mixed.state_stats()


def test_demos_until_kept_extend_the_set_and_keep_its_shards(tmp_path):
    """``motvla data maniskill --until_kept``: seeds are tried in whole shards until N demos are kept; the yield so
    far sizes the next round, every shard already written is reused, and a cap that is reached names the yield."""
    from motvla.sim.dataset import DEMOS_PER_SHARD, write_demos

    calls = []

    def make(i):  # one seed in three succeeds, like PegInsertionSide's planner
        calls.append(i)
        return stack_cube_episode(i) if i % 3 == 0 else Skip("motion planner failed")

    settings = {"env_id": "StackCube-v1", "split": "train", "seed_start": 0}
    out = tmp_path / "train"
    m, attempted = write_demos(out, make, 10, settings, True, None, 1, None, "demos", False)
    kept = m["num_samples"]
    assert kept >= 10 and attempted % DEMOS_PER_SHARD == 0 and kept == len(range(0, attempted, 3))
    assert attempted < 40  # not the 10x cap: sized from the yield
    assert calls == list(range(attempted))  # every seed tried once: the first round's shards were kept
    assert (
        m["requested"] == 10 and m["seeds"] == [0, attempted] and m["filtered"]["motion planner failed"] > 0
    )
    first = {p.name: p.stat().st_mtime_ns for p in out.glob("*.tar")}

    calls.clear()  # asking for more extends the set: only new seeds are tried
    m2, attempted2 = write_demos(out, make, 16, settings, True, None, 1, None, "demos", False)
    assert m2["num_samples"] >= 16 and calls == list(range(attempted, attempted2))
    assert all((out / n).stat().st_mtime_ns == t for n, t in first.items())

    calls.clear()  # a set that keeps enough already is read back whole: not grown, and not cut to fewer seeds
    m3, attempted3 = write_demos(out, make, 12, settings, True, None, 1, None, "demos", False)
    assert calls == [] and attempted3 == attempted2 and m3["num_samples"] == m2["num_samples"]

    def every(i):
        calls.append(i)
        return stack_cube_episode(i)

    small = tmp_path / "val"  # a split smaller than one shard tries the seeds asked for, not a whole shard
    val = {**settings, "split": "val"}
    m4, attempted4 = write_demos(small, every, 4, val, True, None, 1, None, "val", False)
    assert attempted4 == 4 and m4["num_samples"] == 4 and calls == [0, 1, 2, 3]
    calls.clear()
    write_demos(small, every, 4, val, True, None, 1, None, "val", False)
    assert calls == []

    with pytest.raises(
        RuntimeError, match=r"kept \d+ of the 40 demos asked for after 64 attempts \(yield 0.3"
    ):
        write_demos(tmp_path / "capped", make, 40, settings, True, 64, 1, None, "demos", False)
    assert load_manifest(tmp_path / "capped")["num_samples"] == 22  # what was made is there to go on from

    # shards written when their settings held the attempted seed range stay valid
    legacy = tmp_path / "legacy"
    write_shards(legacy, make, 16, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=8, progress=False,
                 extra={"env_id": "StackCube-v1", "split": "train", "seeds": [0, 16]})  # fmt: skip
    calls.clear()
    write_demos(legacy, make, 16, settings, False, None, 1, None, "demos", False)
    assert calls == []
