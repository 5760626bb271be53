"""The action expert's conditioning options: the global (adaLN) h^DE path, the spatial-softmax keypoint encoder,
the random-shift augmentation, the training-time auxiliary object-position loss, and the rollout callback's
success-against-step curve."""

import dataclasses
import json
import types

import numpy as np
import pytest
import torch

from conftest import make_trainer
from helpers.artifacts import demo_like_episode
from helpers.stages import stage2_datamodule
from motvla.data import write_shards
from motvla.data.formats import EPISODE_FORMAT
from motvla.data.stats import compute_episode_stats
from motvla.model.action_expert import ActionExpert, ActionExpertConfig, KeypointEncoder
from motvla.train.ae_dp import ActionExpertDP, random_shift
from motvla.train.callbacks.rollout import RolloutEvaluation

B = 3


def _inputs(cfg: ActionExpertConfig, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    H, Q = cfg.obs_horizon, cfg.num_queries
    return {
        "state": torch.randn(B, H, cfg.state_dim, generator=g),
        "rgb": torch.randint(
            0, 255, (B, H, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g
        ),
        "hde": torch.randn(B, Q, cfg.hde_dim, generator=g),
        "hde_mask": torch.tensor([[1, 1, 0, 0, 0]] * B, dtype=torch.bool),
    }


def _cfg(**kw) -> ActionExpertConfig:
    base = dict(action_dim=4, state_dim=6, action_horizon=8, obs_horizon=3, hde_dim=12, num_queries=5,
                image_size=32, width=32, depth=2, heads=2)  # fmt: skip
    return ActionExpertConfig(**{**base, **kw})


def test_global_hde_path_starts_as_the_cross_attention_expert_then_reads_hde_through_the_modulation():
    torch.manual_seed(0)
    cross = ActionExpert(_cfg())
    with torch.no_grad():
        for p in cross.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    glob = ActionExpert(_cfg(hde_global=True))
    missing, unexpected = glob.load_state_dict(cross.state_dict(), strict=False)
    assert (
        sorted(missing) == [f"hde_global.{i}.{w}" for i in (0, 2) for w in ("bias", "weight")]
        and not unexpected
    )
    obs = _inputs(glob.config)
    x, k = torch.randn(B, 8, 4), torch.randint(0, 100, (B,))
    # zero-initialised: a model that has not trained the path is the cross-attention-only one
    assert torch.allclose(glob(x, k, **obs), cross(x, k, **obs), atol=1e-6)
    with torch.no_grad():
        glob.hde_global[2].weight.normal_(0, 0.5)
        for m in (
            glob,
            cross,
        ):  # cut cross-attention off: h^DE can then reach the chunk only through the modulation
            for blk in m.blocks:
                blk.cross.to_out[0].weight.zero_()
                blk.cross.to_out[0].bias.zero_()
    changed = {**obs, "hde": obs["hde"].clone()}
    changed["hde"][:, 0] = torch.randn(
        B, 12
    )  # an unmasked query (not a constant shift: LayerNorm removes it)
    masked = {**obs, "hde": obs["hde"].clone()}
    masked["hde"][:, 2:] = torch.randn(B, 3, 12)  # masked-out queries: not pooled
    y = glob(x, k, **obs)
    assert not torch.allclose(glob(x, k, **changed), y, atol=1e-4)
    assert torch.allclose(glob(x, k, **masked), y, atol=1e-6)
    assert torch.allclose(cross(x, k, **changed), cross(x, k, **obs), atol=1e-6)  # the control: no other path
    with pytest.raises(ValueError, match="hde_global needs h"):
        _cfg(hde_global=True, hde_dim=None)


def test_state_split_gives_one_token_per_part_and_frame_each_reading_only_its_part():
    torch.manual_seed(0)
    expert = ActionExpert(_cfg(state_split=[2, 3, 1], use_images=False, hde_global=True))
    obs = _inputs(expert.config)
    del obs["rgb"]
    cond, mask = expert.encode_condition(**obs)
    H, Q = expert.config.obs_horizon, expert.config.num_queries
    assert cond.shape == (B, H * 3 + Q, 32) and mask.shape == (B, H * 3 + Q)
    moved = {**obs, "state": obs["state"].clone()}
    moved["state"][:, 1, 2:5] += 1.0  # the second part (widths 2, 3, 1) of the second frame only
    diff = (expert.encode_condition(**moved)[0] - cond).abs().amax(-1)  # (B, L)
    # tokens are frame-major: frame h's parts at 3h, 3h+1, 3h+2, then the h^DE queries
    assert bool((diff[:, 4] > 1e-3).all())
    assert float(diff[:, [i for i in range(H * 3 + Q) if i != 4]].max()) < 1e-6
    x, k = torch.randn(B, 8, 4), torch.randint(0, 100, (B,))
    assert expert(x, k, **obs).shape == (B, 8, 4)
    one = ActionExpert(_cfg(use_images=False))
    assert one.encode_condition(state=obs["state"], hde=obs["hde"])[0].shape == (B, H + Q, 32)
    assert sorted(k for k in one.state_dict() if k.startswith("state_in")) == [
        f"state_in.{i}.{w}" for i in (0, 2) for w in ("bias", "weight")
    ]  # without a split, the keys of the checkpoints written before it
    for bad in ([2, 3], [6, 0]):
        with pytest.raises(ValueError, match="summing to state_dim=6"):
            _cfg(state_split=bad)


def test_target_token_reads_the_chosen_candidate_and_the_words_learn_to_choose():
    torch.manual_seed(0)
    cfg = _cfg(state_dim=7, state_split=[2, 2, 2, 1], target_parts=[1, 2], use_images=False)
    expert = ActionExpert(cfg)
    obs = _inputs(cfg)
    del obs["rgb"]
    H, Q = cfg.obs_horizon, cfg.num_queries
    cond, mask = expert.encode_condition(**obs)
    # parts 0 and 3 per frame, then the target token per frame (the candidates 1 and 2 only through it), then h^DE
    assert cond.shape == (B, H * 2 + H + Q, 32) and mask.shape == (B, H * 2 + H + Q)
    w = expert.target_choice(obs["state"], obs["hde"], obs["hde_mask"])
    assert w.shape == (B, 2) and torch.allclose(w.sum(-1), torch.ones(B))
    assert torch.equal(expert.last_choice, w)  # what encode_condition used, kept for the policy's record
    # with the choice made (candidate 1, the state's columns 4:6), the target tokens read that candidate only
    expert.target_weights = lambda *a: torch.tensor([[0.0, 1.0]] * B)
    cond = expert.encode_condition(**obs)[0]
    target = slice(H * 2, H * 3)
    for cols, moves in ((slice(2, 4), False), (slice(4, 6), True), (slice(0, 2), False)):
        moved = {**obs, "state": obs["state"].clone()}
        moved["state"][..., cols] += 1.0
        diff = (expert.encode_condition(**moved)[0] - cond).abs().amax(-1).detach()  # (B, L)
        assert (float(diff[:, target].max()) > 1e-3) is moves, cols
        if cols.start == 2:  # the candidate not chosen reaches nothing
            assert float(diff.max()) < 1e-6
    del expert.target_weights
    # learned: h^DE tells which candidate the chunk goes to (one query shifted by +-cls); the weights come to pick it
    expert = ActionExpert(cfg)
    opt = torch.optim.AdamW(expert.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    base, cls = torch.randn(Q, cfg.hde_dim, generator=g), torch.randn(cfg.hde_dim, generator=g)

    def batch(n):
        t = torch.randint(0, 2, (n,), generator=g)
        state = torch.randn(n, 1, 7, generator=g).expand(n, H, 7).contiguous()
        hde = base + torch.where(t[:, None, None] == 1, cls, -cls) * (torch.arange(Q) == 0)[:, None]
        goal = torch.stack([state[:, 0, 2:4], state[:, 0, 4:6]], 1)[torch.arange(n), t]
        return state, hde, goal[:, None].expand(n, 8, 2).repeat(1, 1, 2), t

    before = _picks(expert, batch(256))
    for _ in range(150):
        state, hde, actions, _ = batch(64)
        pred = expert(torch.zeros_like(actions), torch.zeros(64, dtype=torch.long), state=state, hde=hde)
        loss = torch.nn.functional.mse_loss(
            pred, actions
        )  # the chunk itself: enough to need the named candidate
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = _picks(expert, batch(256))
    # the weight on the named candidate starts near 0.5 (random init) and must end near 1; 0.9 leaves room for
    # the softmax not being saturated yet at 150 steps
    assert abs(before - 0.5) < 0.2 and after > 0.9, (before, after)
    for bad, msg in (
        (dict(state_split=[2, 2, 2, 1], target_parts=[1, 3]), "widths"),
        (dict(state_split=[2, 2, 2, 1], target_parts=[1]), "at least two"),
        (dict(state_split=None, target_parts=[0, 1]), "needs h"),
    ):
        with pytest.raises(ValueError, match=msg):
            _cfg(state_dim=7, use_images=False, **bad)


@torch.no_grad()
def _picks(expert: ActionExpert, data) -> float:
    """Mean softmax weight on the named candidate."""
    state, hde, _, t = data
    w = expert.target_choice(state, hde)
    return float(w[torch.arange(len(t)), t].mean())


def test_keypoint_encoder_gives_each_heat_maps_expected_x_and_y():
    enc = KeypointEncoder(width=16, num_keypoints=2)
    h = w = 8

    class Peaks(torch.nn.Module):  # map 0 peaks at (row 1, col 6), map 1 at (row 7, col 0)
        def forward(self, x):
            m = torch.full((x.shape[0], 2, h, w), -1e4)
            m[:, 0, 1, 6] = 0.0
            m[:, 1, 7, 0] = 0.0
            return m

    enc.net = Peaks()
    kp = enc.keypoints(torch.zeros(2, 64, 64, 3, dtype=torch.uint8))
    grid = torch.linspace(-1, 1, 8)
    assert torch.allclose(kp[0, 0], torch.stack([grid[6], grid[1]]), atol=1e-5)  # (x = column, y = row)
    assert torch.allclose(kp[0, 1], torch.stack([grid[0], grid[7]]), atol=1e-5)
    m = ActionExpert(_cfg(image_encoder="keypoints", num_keypoints=4, image_size=64))
    cond, mask = m.encode_condition(**_inputs(m.config))
    assert cond.shape == (B, 3 + 3 * 1 + 5, 32) and mask.shape == (B, 11)  # state, one token per frame, h^DE
    # (1,), as FSDP2 needs; a state dict from the first keypoint checkpoints (0-d log_temp) still loads
    sd = {k: v.clone() for k, v in m.images.state_dict().items()}
    sd["log_temp"] = torch.tensor(-0.3)
    m.images.load_state_dict(sd)
    assert m.images.log_temp.shape == (1,) and float(m.images.log_temp) == pytest.approx(-0.3)
    with pytest.raises(ValueError, match="image_encoder must be"):
        _cfg(image_encoder="resnet")


def test_random_shift_moves_every_frame_of_a_window_alike_and_pads_with_the_edge():
    torch.manual_seed(0)
    rgb = torch.randint(0, 255, (16, 3, 12, 12, 3), dtype=torch.uint8)
    out = random_shift(rgb, 2)
    assert out.shape == rgb.shape and out.dtype == torch.uint8
    pad = torch.nn.functional.pad(
        rgb.permute(0, 1, 4, 2, 3).flatten(1, 2).float(), (2, 2, 2, 2), mode="replicate"
    ).view(16, 3, 3, 16, 16)
    shifts = set()
    for b in range(16):  # some one (dy, dx) in [0, 4]^2 reproduces all three frames of window b
        found = [
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if torch.equal(
                pad[b, :, :, dy : dy + 12, dx : dx + 12].permute(0, 2, 3, 1).to(torch.uint8), out[b]
            )
        ]
        assert found, b
        shifts.add(found[0])
    assert len(shifts) > 3  # windows are shifted independently
    assert torch.equal(random_shift(rgb, 0), rgb)  # no shift: the frames themselves


def located_episode(i: int):
    """A demo-like episode whose frames show where it is: a white bar that moves left to right with the progress
    that the privileged state's last 8 dims hold, so an image encoder can learn those dims from the frames."""
    ep = demo_like_episode(i)
    T = len(ep.state)
    rgb = np.zeros((T, 64, 64, 3), np.uint8)
    for t in range(T):
        x = round(t / (T - 1) * 48)
        rgb[t, 24:40, x : x + 16] = 255
    return dataclasses.replace(ep, rgb=rgb)


def _episodes(path, n, start=0):
    write_shards(path, lambda i: located_episode(start + i), n, fmt=EPISODE_FORMAT, prefix="demo",
                 samples_per_shard=2, progress=False,
                 extra={"env_id": "PickCube-v1", "control_mode": "pd_ee_delta_pos", "image_size": 64})  # fmt: skip
    compute_episode_stats(path, progress=False)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("aux")
    _episodes(d / "train", 3)
    _episodes(d / "val", 1, start=50)
    return d


def _dm(d, **kw):
    return stage2_datamodule(d / "train", d / "val", **kw)


def test_aux_target_is_the_normalised_privileged_window_and_its_loss_trains_the_image_encoder(data, tmp_path):
    dm = _dm(data, aux_keys=["privileged"])
    dm.setup()
    batch = next(iter(dm.train_dataloader()))
    ep = {e.key: e for e in (located_episode(i) for i in range(3))}
    norm = dm.state_norm["privileged"]
    for i in range(4):  # the window's frames t-1, t (clamped at the start), normalised
        e, t = ep[batch["key"][i]], int(batch["t"][i])
        rows = [max(t - 1, 0), t]
        np.testing.assert_allclose(batch["aux"][i].numpy(), norm.normalize(e.privileged[rows]), atol=1e-6)
    assert dm.aux_dim == e.privileged.shape[1]

    module = ActionExpertDP(hde="none", backbone_ckpt=None, aux_weight=1.0, random_shift=2,
                            expert={"width": 32, "depth": 1, "heads": 2, "image_encoder": "keypoints"},
                            lr=3e-3, warmup_steps=1, total_steps=40)  # fmt: skip
    module._trainer = types.SimpleNamespace(datamodule=dm)
    module.configure_model()
    module._trainer = None
    assert (
        module.expert.config.aux_dim == dm.aux_dim and module.meta["action_expert"]["aux_dim"] == dm.aux_dim
    )
    module.train()
    batch = {k: v for k, v in batch.items()}
    module.expert.zero_grad()
    denoise, aux = module._loss(batch)
    (denoise + aux).backward()
    enc_grad = sum(float(p.grad.abs().sum()) for p in module.expert.images.parameters() if p.grad is not None)
    head_grad = sum(float(p.grad.abs().sum()) for p in module.expert.aux_head.parameters())
    # the encoder's gradient comes from the aux head: the diffusion loss's is zero at init (adaLN-Zero output)
    assert enc_grad > 0 and head_grad > 0

    def progress_error() -> float:  # the aux prediction's error on the 8 progress dims the frames show
        with torch.no_grad():
            pred = module.expert(torch.zeros(8, 4, 4), torch.zeros(8, dtype=torch.long), return_aux=True,
                                 **module.observation(batch))[1]  # fmt: skip
        return float(torch.nn.functional.mse_loss(pred[..., -8:], batch["aux"][..., -8:]))

    module.eval()  # no shift when measuring
    before, var = progress_error(), float(batch["aux"][..., -8:].var())
    trainer = make_trainer(
        tmp_path, 40, num_sanity_val_steps=0, limit_val_batches=0, enable_checkpointing=False
    )
    trainer.fit(module, datamodule=dm)
    module.eval()
    after = progress_error()
    m = trainer.callback_metrics  # the optimised sum and its two parts, logged apart (aux_weight 1)
    assert float(m["train/loss"]) == pytest.approx(
        float(m["train/denoise_loss"]) + float(m["train/aux_loss"])
    )
    # Threshold: predicting the dims' mean leaves their variance; a quarter of it means the encoder has learnt
    # where the bar is (the head sees only the visual tokens; measured: 0.006 of a 0.41 variance at 80 steps).
    # A loss that never reached the encoder, or one
    # applied to the wrong frames, stays near the variance.
    assert after < 0.25 * var < before, (before, after, var)


def test_aux_and_shift_options_name_what_they_need(data):
    dm = _dm(data, use_rgb=False, state_keys=["state", "privileged"])
    dm.setup()
    for kw, match in (
        ({"aux_weight": 1.0, "expert": {"use_images": False}}, "aux_weight > 0 needs a target"),
        ({"random_shift": 2, "expert": {"use_images": False}}, "random_shift augments the frames"),
    ):
        m = ActionExpertDP(hde="none", backbone_ckpt=None, **kw)
        m._trainer = types.SimpleNamespace(datamodule=dm)
        with pytest.raises(ValueError, match=match):
            m.configure_model()
    with pytest.raises(ValueError, match="must be >= 0"):
        ActionExpertDP(hde="none", backbone_ckpt=None, random_shift=-1)
    with pytest.raises(ValueError, match="aux_keys must name"):
        _dm(data, aux_keys=["poses"])


def test_rollout_callback_appends_a_curve_a_resumed_run_extends_and_draws_it(tmp_path):
    cb = RolloutEvaluation(tag="train")
    trainer = types.SimpleNamespace(default_root_dir=str(tmp_path))
    eps = [{"error": None}] * 10
    cb._append_curve(
        trainer, "PickCube-v1", 1000, {"success_once": 0.3, "success_at_end": 0.1, "per_episode": eps}
    )
    RolloutEvaluation(tag="train")._append_curve(  # a resumed run: a new callback, the same file
        trainer, "PickCube-v1", 2000, {"success_once": 0.8, "success_at_end": 0.5, "per_episode": eps}
    )
    rows = [json.loads(line) for line in (tmp_path / "rollout_curve_train.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1000, 2000] and rows[1]["success_once"] == 0.8
    lo, hi = rows[0]["success_once_ci"]
    assert lo < 0.3 < hi and round(lo, 2) == 0.11 and round(hi, 2) == 0.60  # Wilson 95% for 3 of 10
    png = cb.plot_curve(trainer)
    assert png == tmp_path / "rollout_curve_train.png" and png.stat().st_size > 1000
    with pytest.raises(ValueError, match="tag must be"):
        RolloutEvaluation(tag="a/b")
    # the demos' own seeds only when asked for: they are not the figure to report
    with pytest.raises(ValueError, match="ask for training seeds"):
        RolloutEvaluation(seed_start=0)
    RolloutEvaluation(seed_start=0, training_seeds=True, tag="train")
    with pytest.raises(ValueError, match="training seeds are in"):
        RolloutEvaluation(seed_start=999_995, num_episodes=10, training_seeds=True)
