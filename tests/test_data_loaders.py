"""Loaders over shards: ranks and workers, resampled epochs and their seeds, VQA batches, episode windows and
their normalisation, mixtures of sources."""

import numpy as np
import pytest
import torch

from helpers.episodes import stack_cube_episode, write_stack_cube_episodes
from helpers.shards import write_procedural_set
from motvla.data import (
    BadDataError,
    EpisodeDataModule,
    Mixture,
    Source,
    VQADataModule,
    compute_episode_stats,
    window_indices,
    write_shards,
)
from motvla.data.formats import EPISODE_FORMAT
from motvla.data.vqa import IGNORE


def _keys(dm, which="train"):
    dm.setup()
    loader = dm.train_dataloader() if which == "train" else dm.val_dataloader()
    return [k for b in loader for k in b["key"]]


def test_two_ranks_two_workers_read_every_sample_once(tmp_path, monkeypatch):
    write_procedural_set(tmp_path, n=64, per_shard=8)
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
    write_procedural_set(tmp_path, n=32)
    dm = VQADataModule(train=[Source(str(tmp_path))], batch_size=4, num_workers=2, samples_per_epoch=40)
    dm.setup()
    loader = dm.train_dataloader()
    assert len(loader) == 10 and sum(len(b["key"]) for b in loader) == 40


@pytest.mark.parametrize("workers", [0, 2])
def test_seed_everything_fixes_the_resampled_order(tmp_path, workers):
    """Resampled shards (the training default) follow seed_everything: two runs agree, another seed differs."""
    import lightning as L

    write_procedural_set(tmp_path, n=64, per_shard=4)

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
    write_procedural_set(tmp_path, n=32)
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
    write_stack_cube_episodes(tmp_path, n=6)
    dm = EpisodeDataModule(
        train=str(tmp_path), obs_horizon=3, action_horizon=4, batch_size=8, num_workers=0, resample=False,
        samples_per_epoch=None, shuffle_buffer=0,
    )  # fmt: skip
    dm.setup()
    windows = [(k, int(t)) for b in dm.train_dataloader() for k, t in zip(b["key"], b["t"], strict=True)]
    total = sum(len(stack_cube_episode(i).state) for i in range(6))
    assert len(windows) == total == len(set(windows))
    b = next(iter(dm.train_dataloader()))
    assert b["rgb"].shape[1:] == (3, 8, 8, 3) and b["rgb"].dtype == torch.uint8
    assert b["state"].shape[1:] == (3, 7) and b["actions"].shape[1:] == (4, 4)
    assert b["state"].min() >= -1 - 1e-6 and b["state"].max() <= 1 + 1e-6
    # actions are the frame index: un-normalised, a window at t reads t, t+1, ... clamped at the end
    a = dm.action_norm.unnormalize(b["actions"][0].numpy())[:, 0]
    t, T = int(b["t"][0]), len(stack_cube_episode(int(b["key"][0][3:])).state)
    assert np.allclose(a, np.minimum(np.arange(t, t + 4), T - 1), atol=1e-4)
    assert (
        b["step_text"][0] in stack_cube_episode(0).step_texts
        and b["task_prompt"][0] in stack_cube_episode(0).task_prompts
    )


def test_episode_loader_needs_stats_and_cached_hde(tmp_path):
    write_shards(tmp_path, lambda i: stack_cube_episode(i), 2, fmt=EPISODE_FORMAT, progress=False)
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
    write_procedural_set(tmp_path / "a", n=16, split="train")
    write_procedural_set(tmp_path / "b", n=16, split="val")
    dm = VQADataModule(
        train=[Source(str(tmp_path / "a"), 3.0), Source(str(tmp_path / "b"), 1.0)],
        batch_size=8, num_workers=0, samples_per_epoch=800,
    )  # fmt: skip
    keys = _keys(dm)
    frac = sum("-train-" in k for k in keys) / len(keys)
    assert len(keys) == 800 and abs(frac - 0.75) < 0.06  # ~4 binomial standard deviations at n = 800
