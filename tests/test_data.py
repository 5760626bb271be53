"""Shard formats, writers, loaders, windows, mixtures and bad-data accounting."""

import io
import json
import logging
import os
import tarfile

import numpy as np
import pytest
import torch
import webdataset as wds
from PIL import Image

from motvla.data import (
    BadDataError,
    BadSample,
    Episode,
    EpisodeDataModule,
    Mixture,
    Skip,
    Source,
    VQADataModule,
    VQASample,
    compute_episode_stats,
    load_manifest,
    window_indices,
    write_shards,
)
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT
from motvla.data.pipeline import BadDataTracker, shard_pipeline
from motvla.data.procedural import procedural_sample
from motvla.data.vqa import IGNORE, VQAEncoder


def _proc_set(path, n=64, per_shard=8, split="train", size=32):
    make = lambda i: procedural_sample(i, split=split, image_size=size)  # noqa: E731
    return write_shards(
        path, make, n, fmt=VQA_FORMAT, prefix=f"p-{split}", samples_per_shard=per_shard, progress=False
    )


def _episode(i, T=None, ds=7, da=4, hw=8, hde=False):
    rng = np.random.default_rng(i)
    T = T or int(rng.integers(5, 12))
    step = np.sort(rng.integers(0, 3, T))
    return Episode(
        key=f"ep-{i:04d}",
        rgb=rng.integers(0, 255, (T, hw, hw, 3), dtype=np.uint8),
        state=rng.normal(size=(T, ds)).astype(np.float32),
        actions=(np.arange(T)[:, None] + np.zeros((1, da))).astype(np.float32),  # action t == t
        step=step,
        step_texts=["Move toward the red cube.", "Pick up the red cube.", "Stack it on the green cube."],
        task_prompts=["Stack the red cube on the green cube.", "Put the red cube on top of the green one."],
        env_id="StackCube-v1",
        control_mode="pd_ee_delta_pos",
        seed=1000 + i,
        success=True,
        hde=rng.normal(size=(T, 4, 6)).astype(np.float16) if hde else None,
        hde_mask=np.ones((T, 4), bool) if hde else None,
    )


def _episode_set(path, n=6, **kw):
    m = write_shards(
        path,
        lambda i: _episode(i, **kw),
        n,
        fmt=EPISODE_FORMAT,
        prefix="ep",
        samples_per_shard=2,
        progress=False,
    )
    compute_episode_stats(path, progress=False)
    return m


def _raw_samples(path):
    urls = [os.path.join(path, s["name"]) for s in load_manifest(path)["shards"]]
    return list(wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples()))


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
    back = VQASample.from_wds(_raw_samples(tmp_path)[0])
    assert back.prompt == s.prompt and back.answer == s.answer and back.conversation == s.conversation
    assert np.array_equal(back.images[0], s.images[0])  # PNG is lossless


def test_episode_round_trip(tmp_path):
    ep = _episode(3, hde=True)
    ep.extra = np.random.default_rng(0).normal(size=(len(ep.state), 11)).astype(np.float32)
    write_shards(tmp_path, lambda i: ep, 1, fmt=EPISODE_FORMAT, progress=False)
    back = Episode.from_wds(_raw_samples(tmp_path)[0])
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
    assert Episode.from_wds(_raw_samples(tmp_path / "per_prompt")[0]).hde.shape == (P, *back.hde.shape)
    ep.hde, ep.hde_mask = ep.hde[:1], ep.hde_mask[:1]  # one of the two wordings' h^DE only
    with pytest.raises(BadSample, match=r"or \(P=2, T, Q, D\)"):
        ep.validate()


class Crash(Exception):
    pass


def test_writer_is_deterministic_and_resumes(tmp_path):
    _proc_set(tmp_path / "a", n=40)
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


def _keys(dm, which="train"):
    dm.setup()
    loader = dm.train_dataloader() if which == "train" else dm.val_dataloader()
    return [k for b in loader for k in b["key"]]


def test_two_ranks_two_workers_read_every_sample_once(tmp_path, monkeypatch):
    _proc_set(tmp_path, n=64, per_shard=8)
    seen = []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        dm = VQADataModule(
            train=[Source(str(tmp_path))], batch_size=4, num_workers=2, resample=False, samples_per_epoch=None
        )
        seen.append(_keys(dm))
    a, b = seen
    assert len(a) == len(set(a)) == 32 and len(b) == len(set(b)) == 32
    assert not set(a) & set(b)
    assert set(a) | set(b) == {f"procedural_shapes-train-{i:08d}" for i in range(64)}


def test_resampled_epoch_length_is_what_lightning_sees(tmp_path):
    _proc_set(tmp_path, n=32)
    dm = VQADataModule(train=[Source(str(tmp_path))], batch_size=4, num_workers=2, samples_per_epoch=40)
    dm.setup()
    loader = dm.train_dataloader()
    assert len(loader) == 10 and sum(len(b["key"]) for b in loader) == 40


@pytest.mark.parametrize("workers", [0, 2])
def test_seed_everything_fixes_the_resampled_order(tmp_path, workers):
    """Resampled shards (the training default) follow seed_everything: two runs agree, another seed differs."""
    import lightning as L

    _proc_set(tmp_path, n=64, per_shard=4)

    def order(seed):
        L.seed_everything(seed, verbose=False)
        dm = VQADataModule(
            train=[Source(str(tmp_path))],
            batch_size=4,
            num_workers=workers,
            samples_per_epoch=32,
            shuffle_buffer=0,
        )
        dm.setup()
        return [k for b in dm.train_dataloader() for k in b["key"]]

    a, b, c = order(1), order(1), order(2)
    assert len(a) == 32 and a == b
    assert a != c  # 16 shards drawn with replacement: two seeds giving the same 8 draws has odds ~1e-9


def test_vqa_batches_targets_and_labels(tmp_path):
    _proc_set(tmp_path, n=32)
    dm = VQADataModule(
        train=[Source(str(tmp_path))],
        batch_size=32,
        num_workers=0,
        resample=False,
        samples_per_epoch=None,
        shuffle_buffer=0,
    )
    dm.setup()
    b = next(iter(dm.train_dataloader()))
    tok = dm.tokenizer
    im_end = tok.convert_tokens_to_ids("<|im_end|>")
    for i in range(32):
        if b["is_fast"][i]:
            t = b["query_targets"][i]
            want = [*tok(b["answer"][i], add_special_tokens=False).input_ids, im_end]
            assert t[: len(want)].tolist() == want and (t[len(want) :] == IGNORE).all()
            assert (b["labels"][i] == IGNORE).all()
        else:
            lab = b["labels"][i][b["labels"][i] != IGNORE].tolist()
            assert lab == [*tok(b["answer"][i], add_special_tokens=False).input_ids, im_end]
            assert (b["query_targets"][i] == IGNORE).all()
            # the answer sits at the end of the (left-padded) sequence, after the prompt
            assert b["input_ids"][i, -len(lab) :].tolist() == lab
    assert b["pixel_values"].shape == (32, 3, 32, 32)  # 64 px scenes resized to the encoder's 32 px


def test_window_indices_at_episode_edges():
    obs, act, mask = window_indices(T=10, t=0, obs_horizon=5, action_horizon=4)
    assert obs.tolist() == [0, 0, 0, 0, 0] and act.tolist() == [0, 1, 2, 3] and mask.all()
    obs, act, mask = window_indices(T=10, t=8, obs_horizon=5, action_horizon=4)
    assert (
        obs.tolist() == [4, 5, 6, 7, 8]
        and act.tolist() == [8, 9, 9, 9]
        and mask.tolist() == [True, True, False, False]
    )
    obs, act, mask = window_indices(T=10, t=2, obs_horizon=5, action_horizon=4)
    assert obs.tolist() == [0, 0, 0, 1, 2]


def test_episode_loader_windows_every_frame_and_normalises(tmp_path):
    _episode_set(tmp_path, n=6)
    dm = EpisodeDataModule(
        train=str(tmp_path), obs_horizon=3, action_horizon=4, batch_size=8, num_workers=0, resample=False,
        samples_per_epoch=None, shuffle_buffer=0,
    )  # fmt: skip
    dm.setup()
    windows = [(k, int(t)) for b in dm.train_dataloader() for k, t in zip(b["key"], b["t"], strict=True)]
    total = sum(len(_episode(i).state) for i in range(6))
    assert len(windows) == total == len(set(windows))
    b = next(iter(dm.train_dataloader()))
    assert b["rgb"].shape[1:] == (3, 8, 8, 3) and b["rgb"].dtype == torch.uint8
    assert b["state"].shape[1:] == (3, 7) and b["actions"].shape[1:] == (4, 4)
    assert b["state"].min() >= -1 - 1e-6 and b["state"].max() <= 1 + 1e-6
    # actions are the frame index: un-normalised, a window at t reads t, t+1, ... clamped at the end
    a = dm.action_norm.unnormalize(b["actions"][0].numpy())[:, 0]
    t, T = int(b["t"][0]), len(_episode(int(b["key"][0][3:])).state)
    assert np.allclose(a, np.minimum(np.arange(t, t + 4), T - 1), atol=1e-4)
    assert b["step_text"][0] in _episode(0).step_texts and b["task_prompt"][0] in _episode(0).task_prompts


def test_episode_loader_needs_stats_and_cached_hde(tmp_path):
    write_shards(tmp_path, lambda i: _episode(i), 2, fmt=EPISODE_FORMAT, progress=False)
    with pytest.raises(ValueError, match="motvla data stats"):
        EpisodeDataModule(train=str(tmp_path)).setup()
    compute_episode_stats(tmp_path, progress=False)
    dm = EpisodeDataModule(
        train=str(tmp_path),
        use_hde=True,
        num_workers=0,
        resample=False,
        samples_per_epoch=None,
        max_bad_fraction=0.5,
    )
    dm.setup()
    with pytest.raises(BadDataError, match="no cached h\\^DE"):
        list(dm.train_dataloader())


def test_mixture_proportions(tmp_path):
    class Forever:
        def __init__(self, tag):
            self.tag = tag

        def __iter__(self):
            while True:
                yield self.tag

    mix = Mixture(
        [Forever("a"), Forever("b"), Forever("c")], [0.6, 0.3, 0.1], samples_per_epoch=20000, seed=1
    )
    got = list(mix)
    assert len(got) == 20000
    for tag, w in zip("abc", (0.6, 0.3, 0.1), strict=True):
        assert abs(got.count(tag) / len(got) - w) < 0.015  # ~4 binomial standard deviations at n = 20000


def test_a_weight_0_source_is_not_read_in_a_one_pass_epoch():
    """#14 item 7: once the weighted sources ran out, the weight-0 one used to be read to its end."""
    got = list(Mixture([list("abc"), list("xyz")], [1.0, 0.0], samples_per_epoch=None))
    assert got == list("abc")


def test_mixture_of_shard_sets(tmp_path):
    _proc_set(tmp_path / "a", n=16, split="train")
    _proc_set(tmp_path / "b", n=16, split="val")
    dm = VQADataModule(
        train=[Source(str(tmp_path / "a"), 3.0), Source(str(tmp_path / "b"), 1.0)],
        batch_size=8, num_workers=0, samples_per_epoch=800,
    )  # fmt: skip
    keys = _keys(dm)
    frac = sum("-train-" in k for k in keys) / len(keys)
    assert len(keys) == 800 and abs(frac - 0.75) < 0.06  # ~4 binomial standard deviations at n = 800


# ---------------------------------------------------------------------------------------- bad data


def _tar_with(path, members):
    with tarfile.open(path, "w") as tf:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))


def _good_members(i, size=32):
    s = procedural_sample(i, image_size=size).to_wds()
    return [(f"{s['__key__']}.{k}", v) for k, v in s.items() if k != "__key__"]


def _encoder(tokenizer, max_tokens=512):
    return VQAEncoder(tokenizer, image_size=32, num_image_tokens=16, num_queries=16, max_tokens=max_tokens)


def _run(tokenizer, url, max_bad_fraction=1.0, max_tokens=512, expected=None):
    tracker = BadDataTracker(max_bad_fraction, min_samples=1, name="t")
    pipe = shard_pipeline(
        [str(url)],
        tracker=tracker,
        decode=_encoder(tokenizer, max_tokens),
        resample=False,
        shuffle_buffer=0,
        seed=0,
        expected=expected,
    )
    return [s["key"] for s in pipe], tracker


def test_bad_samples_are_skipped_counted_and_named(tmp_path, tokenizer, caplog):
    members = []
    for i in range(6):
        members += _good_members(i)
    meta = json.loads(members[0][1])
    members += [("bad-missing.json", json.dumps(meta).encode())]  # json says 1 image, none present
    members += [("bad-img.json", json.dumps(meta).encode()), ("bad-img.img0.png", b"not a png")]
    members += [("bad-json.json", b"{not json")]
    long = {**meta, "prompt": "cube " * 600}
    members += [("bad-long.json", json.dumps(long).encode()), ("bad-long.img0.png", members[1][1])]
    members += [("bad-nojson.img0.png", members[1][1])]
    url = tmp_path / "mixed-000000.tar"
    _tar_with(url, members)
    with caplog.at_level(logging.WARNING, logger="motvla.data"):
        keys, tracker = _run(tokenizer, url)
    assert len(keys) == 6 and tracker.good == 6 and tracker.bad == 5
    log = caplog.text
    for key, why in [
        ("bad-missing", "member 'img0.png' is missing"),
        ("bad-img", "not a decodable image"),
        ("bad-json", "not valid JSON"),
        ("bad-long", "over max_tokens=512"),
        ("bad-nojson", "missing the 'json' member"),
    ]:
        assert key in log and why in log, (key, why)
    assert str(url) in log


def test_wrong_shaped_episode_array_is_a_bad_sample(tmp_path):
    good = _episode(0).to_wds()
    bad = dict(_episode(1).to_wds())
    arr = np.zeros((3, 2), np.float32)  # wrong T
    buf = io.BytesIO()
    np.save(buf, arr)
    bad["actions.npy"] = buf.getvalue()
    members = [(f"{s['__key__']}.{k}", v) for s in (good, bad) for k, v in s.items() if k != "__key__"]
    url = tmp_path / "ep-000000.tar"
    _tar_with(url, members)
    tracker = BadDataTracker(1.0, min_samples=1)
    pipe = shard_pipeline(
        [str(url)],
        tracker=tracker,
        decode=lambda r: Episode.from_wds(r),
        resample=False,
        shuffle_buffer=0,
        seed=0,
    )
    assert [e.key for e in pipe] == ["ep-0000"] and tracker.bad == 1
    assert "actions must be (T=" in tracker.examples[0] and "ep-0001" in tracker.examples[0]


def test_corrupt_tar_member_is_reported_not_fatal(tmp_path, tokenizer):
    members = []
    for i in range(4):
        members += _good_members(i)
    url = tmp_path / "c-000000.tar"
    _tar_with(url, members)
    data = bytearray(url.read_bytes())
    # Corrupt the header checksum of the 5th member (3rd sample): the rest of the shard is unreadable.
    off = 0
    for _ in range(4):
        size = int(data[off + 124 : off + 136].rstrip(b"\0 ") or b"0", 8)
        off += 512 + -(-size // 512) * 512
    data[off + 148 : off + 156] = b"9999999\0"
    url.write_bytes(bytes(data))
    keys, tracker = _run(tokenizer, url, expected={str(url): 4})
    assert keys == [f"procedural_shapes-train-{i:08d}" for i in range(2)]
    # tarfile stops quietly at the bad header; the manifest count turns that into 2 recorded bad samples
    assert tracker.bad == 2
    assert str(url) in tracker.examples[0] and "ended after 2 of the 4 samples" in tracker.examples[0]


def test_too_many_bad_samples_stop_the_run(tmp_path, tokenizer):
    members = []
    for i in range(4):
        members += _good_members(i)
    for i in range(4):
        members.append((f"junk{i}.json", b"{"))
    url = tmp_path / "j-000000.tar"
    _tar_with(url, members)
    with pytest.raises(BadDataError, match=r"samples were bad .* max_bad_fraction=10\.0%"):
        _run(tokenizer, url, max_bad_fraction=0.1)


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
    _episode_set(tmp_path, n=4)
    stats = load_manifest(tmp_path)["stats"]
    allstate = np.concatenate([_episode(i).state for i in range(4)])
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


# ------------------------------------------------------------------------------- fast paths, same data


def _pil_decode(data):
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im if im.mode == "RGB" else im.convert("RGB"))
    except Exception:
        return None


def test_small_png_fast_path_gives_pils_pixels_or_defers_to_pil():
    import struct
    import zlib

    from motvla.data.formats import BadSample, decode_png, decode_small_rgb_png, encode_png

    rng = np.random.default_rng(0)
    imgs = [procedural_sample(i, image_size=s).images[0] for i in range(4) for s in (17, 32, 64)]
    imgs += [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for h, w in [(1, 1), (1, 7), (33, 31)]]
    for img in imgs:  # what the writers write takes the fast path, losslessly
        fast = decode_small_rgb_png(encode_png(img))
        assert fast is not None and fast.dtype == np.uint8 and np.array_equal(fast, img)
    others = []
    for mode in ("L", "RGBA", "P"):
        buf = io.BytesIO()
        Image.fromarray(imgs[0]).convert(mode).save(buf, format="PNG")
        others.append(buf.getvalue())
    for data in others:  # other layouts go to PIL, which converts them as before
        assert decode_small_rgb_png(data) is None and np.array_equal(decode_png(data, "x"), _pil_decode(data))
    # Broken files: the fast path never returns pixels PIL would not; decode_png fails exactly when PIL does.
    good = encode_png(imgs[1])
    idat = good.index(b"IDAT") - 4
    (n,) = struct.unpack_from(">I", good, idat)
    broken = [good[:k] for k in (10, 40, len(good) - 5)] + [good + b"junk"]
    for j in range(0, n, 7):
        payload = bytearray(good[idat + 8 : idat + 8 + n])
        payload[j] ^= 0x5A
        chunk = b"IDAT" + bytes(payload)  # a valid CRC over a corrupt zlib stream
        broken.append(
            good[:idat]
            + struct.pack(">I", n)
            + chunk
            + struct.pack(">I", zlib.crc32(chunk))
            + good[idat + 12 + n :]
        )
    for data in broken:
        ref = _pil_decode(data)
        fast = decode_small_rgb_png(data)
        assert fast is None or (ref is not None and np.array_equal(fast, ref))
        if ref is None:
            with pytest.raises(BadSample, match="not a decodable image"):
                decode_png(data, "img0.png")
        else:
            assert np.array_equal(decode_png(data, "img0.png"), ref)


def _reference_batch(encoder, raws, pad_id):
    """The batch as the loader built it before the fast paths: PromptEncoder.encode per sample, rows padded."""
    rows = []
    for raw in raws:
        s = VQASample.from_wds(raw)
        prompt = s.prompt if "<image>" in s.prompt else "<image>" * len(s.images) + s.prompt
        enc = encoder.prompts.encode([*(s.conversation or []), {"role": "user", "content": prompt}])
        answer = [*encoder.prompts.text_ids(s.answer), encoder.prompts.im_end]
        ids, seg, causal = enc.ids, enc.segment, enc.causal
        labels = [IGNORE] * len(ids)
        targets = answer + [IGNORE] * (encoder.num_queries - len(answer))
        if s.mode == "slow":
            ids, seg, causal = ids + answer, seg + [seg[-1]] * len(answer), causal + [True] * len(answer)
            labels, targets = labels + answer, [IGNORE] * encoder.num_queries
        rows.append((ids, seg, causal, labels, targets))
    T = max(len(r[0]) for r in rows)
    out = {k: np.full((len(rows), T), v) for k, v in (("input_ids", pad_id), ("segment", 0), ("causal", True), ("valid", False), ("labels", IGNORE))}  # fmt: skip
    for b, (ids, seg, causal, labels, _) in enumerate(rows):
        for k, v in (("input_ids", ids), ("segment", seg), ("causal", causal), ("valid", True), ("labels", labels)):  # fmt: skip
            out[k][b, T - len(ids) :] = v
    out["position_ids"] = np.maximum(out["valid"].cumsum(1) - 1, 0)
    out["query_targets"] = np.asarray([r[4] for r in rows])
    return out


def test_vqa_loader_matches_the_per_sample_reference(tmp_path):
    def make(i):
        s = procedural_sample(i, image_size=32)
        if i % 5 == 0:
            s.conversation = [{"role": "user", "content": "Hi"}, {"role": "assistant", "content": "Hello."}]
        if i % 7 == 0:
            s.images = [*s.images, procedural_sample(i + 1, image_size=48).images[0]]
            s.prompt = "<image> then <image>: " + s.prompt
        return s

    write_shards(tmp_path, make, 48, fmt=VQA_FORMAT, samples_per_shard=12, progress=False)
    raws = _raw_samples(tmp_path)
    for workers in (0, 2):
        dm = VQADataModule(
            train=[Source(str(tmp_path))], batch_size=48, num_workers=workers, resample=False,
            samples_per_epoch=None, shuffle_buffer=0,
        )  # fmt: skip
        dm.setup()
        by_key = {r["__key__"]: r for r in raws}
        batches = list(dm.train_dataloader())
        assert sorted(k for b in batches for k in b["key"]) == sorted(by_key)
        for b in batches:
            ref = _reference_batch(dm.encoder, [by_key[k] for k in b["key"]], dm.encoder.prompts.pad_id)
            for k, want in ref.items():
                got = b[k].numpy()
                assert got.dtype == (bool if want.dtype == bool else np.int64), k
                assert np.array_equal(got, want), k
            px = b["pixel_values"]
            assert px.shape == (int(b["num_images"].sum()), 3, 32, 32) and px.is_contiguous()
        n_two = sum(b["num_images"].tolist().count(2) for b in batches)
        assert n_two == sum(i % 7 == 0 for i in range(48))


def test_encoder_caches_skip_no_check(tokenizer):
    enc = _encoder(tokenizer, max_tokens=60)
    s = procedural_sample(1, image_size=32)
    ok = VQASample(**{**s.__dict__, "key": "ok", "answer": "Red.", "mode": "fast"})
    long_fast = VQASample(**{**s.__dict__, "key": "long", "answer": "cube " * 20, "mode": "fast"})
    long_slow = VQASample(**{**s.__dict__, "key": "slow", "answer": "cube " * 20, "mode": "slow"})
    first = enc(ok.to_wds())
    again = enc(ok.to_wds())  # from the caches: the same example
    assert again["enc"] is first["enc"] and np.array_equal(again["query_targets"], first["query_targets"])
    for _ in range(2):  # the same prompt, cached, with answers that do not fit: still bad, every time
        with pytest.raises(ValueError, match="more than the 16 queries"):
            enc(long_fast.to_wds())
        with pytest.raises(ValueError, match="over max_tokens=60"):
            enc(long_slow.to_wds())
    bad_role = VQASample(**{**s.__dict__, "key": "role", "conversation": [{"role": "robot", "content": "x"}]})
    for _ in range(2):
        with pytest.raises(ValueError, match="a message must be"):
            enc(bad_role.to_wds())


def test_chunked_decoding_counts_and_orders_like_one_at_a_time(tmp_path, tokenizer):
    members = []
    for i in range(9):
        members += _good_members(i)
        if i % 3 == 1:
            members += [(f"junk{i}.json", b"{not json")]
    url = tmp_path / "m-000000.tar"
    _tar_with(url, members)
    runs = []
    for chunk in (1, 4, 64):
        tracker = BadDataTracker(1.0, min_samples=1, name="t")
        pipe = shard_pipeline(
            [str(url)], tracker=tracker, decode=_encoder(tokenizer), resample=False, shuffle_buffer=0,
            seed=0, decode_chunk=chunk,
        )  # fmt: skip
        runs.append(([s["key"] for s in pipe], tracker.summary(), tracker.examples))
    assert runs[0] == runs[1] == runs[2]
    keys, summary, examples = runs[0]
    assert len(keys) == 9 and summary["bad"] == 3 and all(str(url) in e for e in examples)


def test_rollout_refuses_a_policy_trained_on_another_camera():
    from types import SimpleNamespace

    from motvla.sim.env import camera_record
    from motvla.sim.rollout import rollout

    def never(*a, **k):
        raise AssertionError("the environment must not be built")

    old = {"eye": [0.3, 0.0, 0.6], "target": [-0.1, 0.0, 0.1], "fov": 1.5708}
    policy = SimpleNamespace(camera=old, env_id="PickCube-v1", image_size=64, control_mode=None)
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
    _proc_set(tmp_path / "plain", n=8)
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
        enc(_raw_samples(tmp_path / "a")[0])
    _state_set(tmp_path / "c", dim=3, stats={"min": [0] * 3, "max": [1] * 3})
    mixed = VQADataModule(train=[Source(str(tmp_path / "a")), Source(str(tmp_path / "c"))], state_dim=5, **kw)
    with pytest.raises(ValueError, match="different widths"):
        mixed.state_stats()


def test_demos_until_kept_extend_the_set_and_keep_its_shards(tmp_path):
    """``motvla data maniskill --until_kept``: seeds are tried in whole shards until N demos are kept; the yield so
    far sizes the next round, every shard already written is reused, and a cap that is reached names the yield."""
    from motvla.sim.dataset import DEMOS_PER_SHARD, _write_demos

    calls = []

    def make(i):  # one seed in three succeeds, like PegInsertionSide's planner
        calls.append(i)
        return _episode(i) if i % 3 == 0 else Skip("motion planner failed")

    settings = {"env_id": "StackCube-v1", "split": "train", "seed_start": 0}
    out = tmp_path / "train"
    m, attempted = _write_demos(out, make, 10, settings, True, None, 1, None, "demos", False)
    kept = m["num_samples"]
    assert kept >= 10 and attempted % DEMOS_PER_SHARD == 0 and kept == len(range(0, attempted, 3))
    assert attempted < 40  # not the 10x cap: sized from the yield
    assert calls == list(range(attempted))  # every seed tried once: the first round's shards were kept
    assert (
        m["requested"] == 10 and m["seeds"] == [0, attempted] and m["filtered"]["motion planner failed"] > 0
    )
    first = {p.name: p.stat().st_mtime_ns for p in out.glob("*.tar")}

    calls.clear()  # asking for more extends the set: only new seeds are tried
    m2, attempted2 = _write_demos(out, make, 16, settings, True, None, 1, None, "demos", False)
    assert m2["num_samples"] >= 16 and calls == list(range(attempted, attempted2))
    assert all((out / n).stat().st_mtime_ns == t for n, t in first.items())

    calls.clear()  # a set that keeps enough already is read back whole: not grown, and not cut to fewer seeds
    m3, attempted3 = _write_demos(out, make, 12, settings, True, None, 1, None, "demos", False)
    assert calls == [] and attempted3 == attempted2 and m3["num_samples"] == m2["num_samples"]

    def every(i):
        calls.append(i)
        return _episode(i)

    small = tmp_path / "val"  # a split smaller than one shard tries the seeds asked for, not a whole shard
    val = {**settings, "split": "val"}
    m4, attempted4 = _write_demos(small, every, 4, val, True, None, 1, None, "val", False)
    assert attempted4 == 4 and m4["num_samples"] == 4 and calls == [0, 1, 2, 3]
    calls.clear()
    _write_demos(small, every, 4, val, True, None, 1, None, "val", False)
    assert calls == []

    with pytest.raises(
        RuntimeError, match=r"kept \d+ of the 40 demos asked for after 64 attempts \(yield 0.3"
    ):
        _write_demos(tmp_path / "capped", make, 40, settings, True, 64, 1, None, "demos", False)
    assert load_manifest(tmp_path / "capped")["num_samples"] == 22  # what was made is there to go on from

    # shards written when their settings held the attempted seed range stay valid
    legacy = tmp_path / "legacy"
    write_shards(legacy, make, 16, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=8, progress=False,
                 extra={"env_id": "StackCube-v1", "split": "train", "seeds": [0, 16]})  # fmt: skip
    calls.clear()
    _write_demos(legacy, make, 16, settings, False, None, 1, None, "demos", False)
    assert calls == []
