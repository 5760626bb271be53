"""NaN / inf is refused where it enters (issue #14 item 3): episode arrays (made, written, decoded), episode
statistics (computed and loaded), the state token's scaling, and a non-finite gradient during training.

Each of these used to pass silently: NaN data trained to NaN weights that then replaced the good checkpoint.
"""

from __future__ import annotations

import io
import json
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_trainer
from helpers.episodes import small_episode
from motvla.cli import main
from motvla.data import EpisodeDataModule, Source, VQADataModule, write_shards
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT, BadSample, Episode
from motvla.data.pipeline import BadDataError
from motvla.data.procedural import procedural_sample
from motvla.data.shards import load_manifest
from motvla.data.stats import Normalizer, compute_episode_stats
from motvla.model.state import StateEncoder
from motvla.train.ae_dp import ActionExpertDP
from motvla.train.de_sft import DomainExpertSFT


def _write_episodes(path: Path, n: int = 6, stats: bool = True) -> Path:
    write_shards(path, small_episode, n, fmt=EPISODE_FORMAT, prefix="ep", samples_per_shard=2, progress=False)
    if stats:
        compute_episode_stats(path, progress=False)
    return path


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _poison_shard(shard: Path, key: str, member: str, value: float) -> None:
    """Rewrites ``shard`` with one value of ``key``'s ``member`` (e.g. ``actions.npy``) set to ``value``, as a
    writer without the finiteness check (or a corrupted file) would have left it; the sample count is kept."""
    with tarfile.open(shard) as tf:
        members = [(m.name, tf.extractfile(m).read()) for m in tf.getmembers()]
    out = []
    for name, data in members:
        if name == f"{key}.{member}":
            a = np.load(io.BytesIO(data))
            a.flat[3] = value
            data = _npy(a)
        out.append((name, data))
    with tarfile.open(shard, "w") as tf:
        for name, data in out:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))


def _shard_of(path: Path, key: str) -> Path:
    index = int(key.rsplit("-", 1)[1])
    return path / load_manifest(path)["shards"][index // 2]["name"]


# ---------------------------------------------------------------------------------------------- (a) episode arrays


@pytest.mark.parametrize("name", ["state", "actions", "privileged"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_an_episode_with_a_non_finite_array_cannot_be_made(name, value):
    good = small_episode(0)
    a = getattr(good, name).copy()
    a[2, 1] = value
    with pytest.raises(
        BadSample, match=rf"{name} of episode 'ep-0000' holds 1 non-finite value.*{name}\[2, 1\]"
    ):
        small_episode(0, **{name: a})


def test_a_non_finite_episode_is_not_written(tmp_path):
    """An array changed after the episode was made (as the feature cache adds ``hde``) is checked again on write."""
    ep = small_episode(1)
    ep.actions[4, 0] = np.nan
    with pytest.raises(BadSample, match=r"actions of episode 'ep-0001'"):
        ep.to_wds()

    def make(i: int) -> Episode:
        e = small_episode(i)
        if i == 3:
            e.state[0, 0] = np.inf
        return e

    with pytest.raises(BadSample, match=r"state of episode 'ep-0003'"):
        write_shards(tmp_path / "eps", make, 4, fmt=EPISODE_FORMAT, samples_per_shard=2, progress=False)
    assert not list((tmp_path / "eps").glob("*-000001.tar"))  # the shard with it was not written


def test_a_non_finite_episode_in_a_shard_is_a_bad_sample_of_training(tmp_path):
    """Decoded for training, an episode with NaN actions is a bad sample named with its shard and array; past
    ``max_bad_fraction`` the run stops (it used to train on NaN windows)."""
    d = _write_episodes(tmp_path / "eps")
    shard = _shard_of(d, "ep-0003")
    _poison_shard(shard, "ep-0003", "actions.npy", np.nan)
    dm = EpisodeDataModule(
        str(d), obs_horizon=2, action_horizon=4, use_rgb=False, batch_size=4, num_workers=0,
        samples_per_epoch=None, resample=False, shuffle_buffer=0,
    )  # fmt: skip
    dm.setup()
    with pytest.raises(BadDataError) as e:
        for _ in dm.train_dataloader():
            pass
    msg = str(e.value)
    assert "1 of 6 samples were bad" in msg and "'ep-0003'" in msg and str(shard) in msg
    assert "actions of episode 'ep-0003' holds 1 non-finite value" in msg


# ---------------------------------------------------------------------------------------------- (b) statistics


def test_data_stats_refuses_non_finite_values_naming_shard_sample_and_array(tmp_path, capsys):
    d = _write_episodes(tmp_path / "eps", stats=False)
    shard = _shard_of(d, "ep-0004")
    _poison_shard(shard, "ep-0004", "privileged.npy", np.inf)
    with pytest.raises(SystemExit) as e:
        main(["data", "stats", str(d)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"{shard}: sample 'ep-0004'" in err and "privileged of episode 'ep-0004'" in err
    assert "No statistics were written" in err
    assert "stats" not in load_manifest(d)  # no NaN statistics in the manifest


def test_non_finite_statistics_are_refused_where_they_are_loaded(tmp_path):
    d = _write_episodes(tmp_path / "eps")
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["stats"]["actions"]["max"][1] = float("nan")  # json writes NaN; json.loads reads it back
    (d / "manifest.json").write_text(json.dumps(manifest))
    dm = EpisodeDataModule(str(d), obs_horizon=2, action_horizon=4, use_rgb=False, num_workers=0)
    with pytest.raises(
        ValueError, match=re.escape(f"{d}/manifest.json stats.actions max holds 1 non-finite")
    ):
        dm.setup()
    with pytest.raises(ValueError, match=r"stats\.state min holds"):
        Normalizer({"min": [0.0, float("-inf")], "max": [1.0, 1.0]}, where="stats.state")

    # the robot VQA manifests' state_stats (stage 1's state token scaling)
    def make(i: int):
        s = procedural_sample(i, image_size=32)
        s.state = np.zeros(3, np.float32)
        return s

    stats = {"min": [0.0, 0.0, 0.0], "max": [1.0, float("inf"), 1.0]}
    write_shards(tmp_path / "robot", make, 4, fmt=VQA_FORMAT, progress=False, extra={"state_stats": stats})
    vqa = VQADataModule(train=[Source(str(tmp_path / "robot"))], state_dim=3, num_workers=0)
    with pytest.raises(
        ValueError, match=re.escape(f"{tmp_path}/robot/manifest.json state_stats max holds 1 non")
    ):
        vqa.state_stats()


# ---------------------------------------------------------------------------------------------- (c) the state token


def test_the_state_token_refuses_non_finite_scaling():
    enc = StateEncoder(3, 8)
    with pytest.raises(
        ValueError, match=r"the state token's statistics min holds 1 non-finite value.*min\[1\]"
    ):
        enc.set_stats({"min": [0.0, float("nan"), 0.0], "max": [1.0, 1.0, 1.0]})
    with pytest.raises(ValueError, match=r"robot.json max holds"):
        enc.set_stats({"min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, float("inf")]}, where="robot.json")
    assert not bool(enc.has_stats) and torch.isfinite(enc.lo).all()  # nothing was set
    # a checkpoint whose scaling buffers hold NaN is refused when loaded
    sd = StateEncoder(3, 8).state_dict()
    sd["scale"] = torch.tensor([1.0, float("nan"), 1.0])
    with pytest.raises(ValueError, match=r"state token's scaling scale in this checkpoint holds NaN"):
        enc.load_state_dict(sd)


# ---------------------------------------------------------------------------------------------- (d) gradients


class _InfGradAt:
    """A callback that makes the gradient of one trainable parameter infinite at ``step`` (the loss stays
    finite): what an overflow in the backward pass does."""

    def __init__(self, step: int) -> None:
        self.step = step
        self.name: str | None = None

    def hook(self, trainer, module) -> None:
        name, p = next((n, p) for n, p in module.named_parameters() if p.requires_grad)
        self.name = name
        p.register_hook(lambda g: torch.full_like(g, float("inf")) if module.global_step == self.step else g)


def _fit_until_inf_grad(module, dm, root: Path, step: int) -> tuple[_InfGradAt, dict]:
    from lightning.pytorch.callbacks import Callback, ModelCheckpoint

    inf = _InfGradAt(step)
    hook = type("Hook", (Callback,), {"on_train_start": lambda self, t, m: inf.hook(t, m)})()
    ckpt = ModelCheckpoint(dirpath=root / "ckpt", every_n_train_steps=1, save_last=True)
    trainer = make_trainer(root, 8, callbacks=[hook, ckpt], limit_val_batches=0, num_sanity_val_steps=0)
    with pytest.raises(FloatingPointError) as e:
        trainer.fit(module, datamodule=dm)
    last = torch.load(root / "ckpt" / "last.ckpt", weights_only=False)
    return inf, {"error": str(e.value), "last": last}


def test_a_non_finite_gradient_stops_stage_2_and_keeps_the_checkpoint(tmp_path):
    """An infinite gradient with a finite loss ends the run before the optimiser step: the error names the step,
    the parameter and the batch's samples; last.ckpt stays the one of the step before, finite, and the weights
    are those it holds (without the check AdamW wrote NaN into them and the next checkpoint kept them)."""
    d = _write_episodes(tmp_path / "eps")
    dm = EpisodeDataModule(
        str(d),
        obs_horizon=2,
        action_horizon=4,
        use_rgb=False,
        batch_size=4,
        num_workers=0,
        samples_per_epoch=16,
    )
    module = ActionExpertDP(
        hde="none", backbone_ckpt=None, expert={"width": 32, "depth": 1, "heads": 2, "use_images": False},
        total_steps=8, use_ema=False,
    )  # fmt: skip
    inf, out = _fit_until_inf_grad(module, dm, tmp_path, step=2)
    assert inf.name is not None and inf.name.startswith("expert.")
    assert "the gradients of 1 parameter(s) hold NaN or inf at step 2 (batch samples ['ep-" in out["error"]
    assert f"first ['{inf.name}']" in out["error"] and "the loss was finite" in out["error"]
    last = out["last"]
    assert last["global_step"] == 2
    assert all(torch.isfinite(v).all() for v in last["state_dict"].values() if v.is_floating_point())
    now = module.state_dict()
    assert all(torch.equal(now[k], v) for k, v in last["state_dict"].items())  # the optimiser did not step


def test_a_non_finite_gradient_stops_stage_1(tmp_path):
    write_shards(
        tmp_path / "vqa", lambda i: procedural_sample(i, image_size=32), 32, fmt=VQA_FORMAT,
        samples_per_shard=32, progress=False,
    )  # fmt: skip
    dm = VQADataModule(
        train=[Source(str(tmp_path / "vqa"))], batch_size=8, num_workers=0, samples_per_epoch=32
    )
    module = DomainExpertSFT(model_overrides={"state_dim": 0}, lr=1e-3, warmup_steps=1, total_steps=8)
    inf, out = _fit_until_inf_grad(module, dm, tmp_path, step=1)
    assert "hold NaN or inf at step 1 (batch samples ['procedural" in out["error"]
    assert f"first ['{inf.name}']" in out["error"]
    assert out["last"]["global_step"] == 1
    assert all(torch.isfinite(v).all() for v in out["last"]["state_dict"].values() if v.is_floating_point())
