"""The h^DE feature cache of stage 2 (`motvla data cache-features`): the same conditioning as the online path, one
h^DE per prompt paraphrase, bfloat16, and a cache shared by two processes."""

import json

import pytest
import torch

from helpers.artifacts import PROMPTS, demo_like_episode, write_episodes
from helpers.stages import TINY_EXPERT, stage2_datamodule
from motvla.train.ae_dp import ActionExpertDP
from motvla.train.features import cache_features


def test_feature_cache_gives_the_same_conditioning_as_online(data, stage1, tmp_path):
    cache = tmp_path / "cache"
    m = cache_features(stage1, data / "train", cache, progress=False)
    assert m["features"]["num_queries"] == 16 and m["features"]["backbone"]["trained_hash"]
    kw = {"prompt_choice": "first", "resample": False, "samples_per_epoch": None, "shuffle_buffer": 0}
    cached = stage2_datamodule(cache, use_hde=True, **kw)
    online = stage2_datamodule(data / "train", **kw)
    cached.setup(), online.setup()
    assert cached.stats == online.stats
    module = ActionExpertDP(backbone_ckpt=str(stage1), hde="online", expert=TINY_EXPERT)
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
    again = stage2_datamodule(cache, use_hde=True, **kw)
    again.setup()
    assert not torch.equal(next(iter(again.train_dataloader()))["hde"], first)


def test_feature_cache_of_every_paraphrase_gives_each_window_its_own_wordings_hde(data, stage1, tmp_path):
    """``--prompts all``: one h^DE per task prompt paraphrase; a window drawn with a random wording carries that
    wording's h^DE, the online path's for the same prompt (stage 2 varies the language as stage 1 does)."""
    m = cache_features(stage1, data / "train", tmp_path / "all", progress=False, prompts="all")
    assert m["features"]["prompt"] == "all"
    kw = {"resample": False, "samples_per_epoch": None, "shuffle_buffer": 0, "batch_size": 64}
    dm = stage2_datamodule(tmp_path / "all", use_hde=True, prompt_choice="random", **kw)
    online = stage2_datamodule(data / "train", **kw)
    dm.setup(), online.setup()
    module = ActionExpertDP(backbone_ckpt=str(stage1), hde="online", expert=TINY_EXPERT)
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
    first = stage2_datamodule(tmp_path / "all", use_hde=True, prompt_choice="first", **kw)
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
        dm = stage2_datamodule(d, use_hde=True, **kw)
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
    with pytest.raises(ValueError, match=r"--dtype 'int8': use one of auto, fp32, bf16, fp16"):
        cache_features(stage1, data / "train", tmp_path / "x", progress=False, dtype="int8")


def test_feature_cache_shared_by_processes_is_the_one_process_cache(stage1, tmp_path):
    """`motvla data cache-features` launched as 2 processes (torchrun's RANK / WORLD_SIZE): each writes every
    other shard, rank 0 waits and writes the manifest; every file is byte for byte the one-process cache."""
    import os
    import subprocess
    import sys

    write_episodes(tmp_path / "episodes", 6)  # 3 shards of 2 episodes: rank 0 writes 2, rank 1 writes 1
    one = cache_features(stage1, tmp_path / "episodes", tmp_path / "one", progress=False)
    argv = [sys.executable, "-m", "motvla.cli", "data", "cache-features", "--checkpoint", str(stage1),
            "--shards", str(tmp_path / "episodes"), "--out", str(tmp_path / "two")]  # fmt: skip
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
