"""``MoTVLA.from_bagel`` against an independent reference of BAGEL (``tests/helpers/bagel_reference.py``): a
checkpoint in BAGEL's own layout, and BAGEL's forward written from its modeling code, not from motvla's."""

import json
import sys
from pathlib import Path

import pytest
import torch

from motvla import CheckpointError, MoTVLA

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import bagel_reference as ref

IMAGE = 24  # a 6x6 patch grid inside BAGEL's 8x8 position grid: extrapolated ids differ from 0..35
PROMPT = "What colour is the cube on the left?"
# fp32 on both sides; the logits span about +-20 (std 4), so 1e-4 is float rounding, while any wrong tensor, id or
# mask moves them by O(1) (the "before" figures of benchmarks/bagel_fidelity.py).
ATOL = 1e-4


@pytest.fixture(scope="module")
def bagel(tmp_path_factory, tokenizer):
    c = ref.TinyBagel()
    d = tmp_path_factory.mktemp("bagel")
    sd = ref.write_checkpoint(d, c, tokenizer)
    return d, c, sd


@pytest.fixture(scope="module")
def model(bagel):
    d, _, _ = bagel
    return MoTVLA.from_bagel(d, vision={"image_size": IMAGE}).eval()


def _image(seed=0):
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(3, IMAGE, IMAGE, generator=g)
    return img, (img - 0.5) / 0.5  # motvla's input, BAGEL's normalised tensor


def test_config_as_bagel_builds_it(model, bagel):
    _, c, sd = bagel
    cfg = model.config
    assert cfg.generalist_qk_norm and not cfg.tie_word_embeddings  # the file names neither qk_norm nor rope
    assert cfg.rope_theta == c.theta
    assert cfg.vision.num_hidden_layers == c.vit_layers == c.vit_layers_in_config - 1
    assert cfg.vision.pos_embed_grid == c.grid and cfg.prompt_format == "bagel"
    assert torch.equal(model.lm_head.weight, sd["language_model.lm_head.weight"])
    assert not torch.equal(model.lm_head.weight, model.embed_tokens.weight)
    # the generation expert is not the domain expert: the expert is mirrored from the understanding weights
    exp = model.layers[1].exp.self_attn.q_proj.weight
    assert torch.equal(exp, sd["language_model.model.layers.1.self_attn.q_proj.weight"])


def test_image_tokens_equal_bagel(model, bagel):
    _, c, sd = bagel
    img, norm = _image()
    with torch.no_grad():
        got = model.vision(model.vision.preprocess([img]))[0]
    want = ref.image_tokens(sd, c, norm)
    assert got.shape == want.shape == (36, c.hidden)
    assert (got - want).abs().max() < 1e-5 * want.abs().max()


def _our_logits(model, prompt, images=None):
    ids, layout, pv = model.encode(prompt, images)
    with torch.no_grad():
        out = model.generalist_logits(ids, layout, pv)[0]
    return ids[0], layout, out


@pytest.mark.parametrize("with_image", [False, True], ids=["text", "image"])
def test_prompt_and_logits_equal_bagel_chat(model, bagel, tokenizer, with_image):
    _, c, sd = bagel
    img, norm = _image()
    ids, layout, got = _our_logits(model, PROMPT, [img] if with_image else None)
    splits, want_ids, _ = ref.chat_splits(sd, c, tokenizer, PROMPT, [norm] if with_image else [])
    pad = model.prompts.image_pad
    assert [(-1 if t == pad else t) for t in ids.tolist()] == want_ids  # BAGEL's format, token for token
    assert layout.position_ids[0].tolist() == [p for s in splits for p in s.positions]
    want = ref.logits(sd, ref.llm_hidden(sd, c, splits))
    assert (got - want).abs().max() < ATOL
    assert want.std() > 1.0  # far from trivial logits


def test_greedy_decoding_equals_bagel(model, bagel, tokenizer):
    _, c, sd = bagel
    img, norm = _image(1)
    got = model.slow_reason(PROMPT, images=img, max_new_tokens=8, stop_at_eos=False).token_ids[0]
    splits, _, nxt = ref.chat_splits(sd, c, tokenizer, PROMPT, [norm])
    assert got == ref.greedy(sd, c, splits, nxt, 8)


def _expert_as_moe_gen(model, sd):
    """BAGEL's state dict with the model's domain expert written into the generation expert's slots."""
    out = dict(sd)
    lm = "language_model.model."
    for i, layer in enumerate(model.layers):
        for name, p in layer.exp.named_parameters():
            head, _, leaf = name.rpartition(".")
            if head in ("q_norm", "k_norm"):
                key = f"{lm}layers.{i}.self_attn.{head}_moe_gen.{leaf}"
            elif head.startswith("self_attn."):
                key = f"{lm}layers.{i}.{head}_moe_gen.{leaf}"
            elif head.startswith("mlp."):
                key = f"{lm}layers.{i}.mlp_moe_gen.{head[4:]}.{leaf}"
            else:
                key = f"{lm}layers.{i}.{head}_moe_gen.{leaf}"
            assert key in out, key
            out[key] = p.detach().clone()
    out[lm + "norm_moe_gen.weight"] = model.expert_norm.weight.detach().clone()
    return out


@pytest.mark.parametrize("with_image", [False, True], ids=["text", "image"])
def test_expert_path_equals_bagel_mot(bagel, tokenizer, with_image):
    """The fast path = BAGEL's MoT forward with the queries as generation tokens (a full split routed to the
    ``*_moe_gen`` weights, positions continuing), the expert trained away from the generalist."""
    d, c, sd = bagel
    model = MoTVLA.from_bagel(d, vision={"image_size": IMAGE}).eval()
    with torch.no_grad():
        for layer in model.layers:
            for p in layer.exp.parameters():
                p.add_(torch.randn_like(p) * 0.05)
        model.expert_norm.weight.mul_(1.3)
        model.queries.normal_(0, 0.5)
    img, norm = _image(2)
    ids, layout, pv = model.encode(PROMPT, [img] if with_image else None)
    with torch.no_grad():
        got = model(ids, layout, pv)
    moe = _expert_as_moe_gen(model, sd)
    splits, _, nxt = ref.chat_splits(moe, c, tokenizer, PROMPT, [norm] if with_image else [])
    Q = model.config.num_queries
    splits.append(ref.Split(model.queries.detach(), list(range(nxt, nxt + Q)), "full", gen=True))
    hidden = ref.llm_hidden(moe, c, splits)[-Q:]
    assert (got.hidden[0] - hidden).abs().max() < 1e-5
    assert (got.logits[0] - ref.logits(moe, hidden)).abs().max() < ATOL


def test_a_full_depth_vit_is_named(bagel, tmp_path, tokenizer):
    """A checkpoint holding every layer vit_config.json names is not one BAGEL's loaders read."""
    c = ref.TinyBagel(vit_layers_in_config=2)  # holds 1 layer but the config says 2 -> BAGEL builds 1: fine
    ref.write_checkpoint(tmp_path, c, tokenizer)
    cfg = json.loads((tmp_path / "vit_config.json").read_text())
    (tmp_path / "vit_config.json").write_text(json.dumps({**cfg, "num_hidden_layers": 1}))
    with pytest.raises(CheckpointError, match=r"holds 1 ViT layers, but BAGEL builds 0.*num_hidden_layers=2"):
        MoTVLA.from_bagel(tmp_path)


def test_config_overrides_bagel_ignores_are_warned(tmp_path, tokenizer):
    c = ref.TinyBagel(vit_layers_in_config=2, extra_llm_config={"qk_norm": False})
    ref.write_checkpoint(tmp_path, c, tokenizer)
    with pytest.warns(UserWarning, match="qk_norm=False, which BAGEL's loaders override with True"):
        m = MoTVLA.from_bagel(tmp_path)
    assert m.config.generalist_qk_norm
    assert m.config.vision.image_size == c.grid * c.patch  # the default 378 px capped at BAGEL's largest grid


def test_bagel_image_size_must_fit_its_patching(bagel):
    d, _, _ = bagel
    with pytest.raises(ValueError, match="not a multiple of patch_size=4"):
        MoTVLA.from_bagel(d, vision={"image_size": 26})
    with pytest.raises(ValueError, match="larger than the position table's 8x8"):
        MoTVLA.from_bagel(d, vision={"image_size": 36})


def test_joint_reference_equals_fast_path_in_bagels_layout(model):
    """The oracle the fast path is held to elsewhere agrees with it under BAGEL's shared image positions."""
    img, _ = _image(3)
    ids, layout, pv = model.encode(["<image> Where is it?", "Pick it up."], [[img], []])
    with torch.no_grad():
        fast = model(ids, layout, pv)
        joint, _ = model.joint_forward(ids, layout, pv)
    assert (fast.hidden - joint.hidden).abs().max() < 1e-5
    P = model.config.vision.num_image_tokens
    pos = layout.position_ids[0][layout.valid[0]].tolist()
    assert pos[: P + 3] == [0] * (P + 2) + [1]  # the image split at one position, the text one later
