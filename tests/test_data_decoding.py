"""Bad data skipped, counted and named (a run stops past its allowance), and the decoding fast paths giving the
same data as the per-sample reference."""

import io
import json
import logging
import tarfile

import numpy as np
import pytest
from PIL import Image

from helpers.episodes import stack_cube_episode
from helpers.shards import raw_samples
from motvla.data import (
    BadDataError,
    Episode,
    Source,
    VQADataModule,
    VQASample,
    write_shards,
)
from motvla.data.formats import VQA_FORMAT
from motvla.data.pipeline import BadDataTracker, shard_pipeline
from motvla.data.procedural import procedural_sample
from motvla.data.vqa import IGNORE, VQAEncoder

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
    good = stack_cube_episode(0).to_wds()
    bad = dict(stack_cube_episode(1).to_wds())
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
    raws = raw_samples(tmp_path)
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
