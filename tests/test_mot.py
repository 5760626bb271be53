"""Mixture-of-Transformers invariants: mirroring, fast path == joint reference, no leakage, masks."""

import numpy as np
import pytest
import torch

from motvla import MoTVLA
from motvla.model.masks import TokenLayout, block_mask, dense_mask, segment_mask_mod


def _batch(model, with_images=True):
    prompts = [
        "Your meta task is: stack the red cube on the green cube.",
        "Your meta task is: pick up the cube.",
    ]
    images = None
    if with_images:
        s = model.config.vision.image_size
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 255, (s, s, 3), dtype=np.uint8) for _ in prompts]
    return model.encode(prompts, images)


def _perturbed(**overrides):
    m = MoTVLA.from_preset("debug", **overrides)
    # Perturb the generalist away from its init so that mirroring is a real copy, not ones == ones.
    with torch.no_grad():
        for n, p in m.named_parameters():
            if ".gen." in n or n == "norm.weight":
                p.add_(torch.randn_like(p) * 0.05)
    m.mirror_expert()
    return m.eval()


@pytest.fixture(params=[False, True], ids=["no-qk-norm", "qk-norm"])
def model(request):
    return _perturbed(generalist_qk_norm=request.param)


def test_mirrored_expert_computes_the_generalist_function(model):
    input_ids, layout, pv = _batch(model)
    with torch.no_grad():
        h = model.embed(input_ids, pv)
        # Route every token to the expert: after mirroring it must equal the generalist.
        gen = model.norm(model.generalist(h, layout))
        mask = dense_mask(layout)
        rope = model.rotary_emb(h, layout.position_ids)
        from motvla.model.layers import attend

        x = h
        for layer in model.layers:
            q, k, v = layer.exp.qkv(x, rope)
            x = layer.exp.finish(x, attend(q, k, v, mask))
        exp = model.expert_norm(x)
    assert torch.allclose(gen[layout.valid], exp[layout.valid], atol=1e-6)
    # And it is a copy, not a shared tensor: training the expert must not move the generalist.
    assert (
        model.layers[0].exp.mlp.up_proj.weight.data_ptr() != model.layers[0].gen.mlp.up_proj.weight.data_ptr()
    )


def test_mirror_detects_difference_when_expert_changes(model):
    with torch.no_grad():
        model.layers[0].exp.mlp.up_proj.weight.add_(0.1)
    input_ids, layout, _ = _batch(model, with_images=False)
    with torch.no_grad():
        fast = model(input_ids, layout)
        model.mirror_expert()
        fast2 = model(input_ids, layout)
    assert not torch.allclose(fast.hidden, fast2.hidden, atol=1e-4)


def test_fast_path_equals_joint_reference_outputs_and_expert_grads(model):
    input_ids, layout, pv = _batch(model)
    for p in model.parameters():
        p.requires_grad_(False)
    expert = [
        p for n, p in model.named_parameters() if ".exp." in n or n in ("expert_norm.weight", "queries")
    ]
    for p in expert:
        p.requires_grad_(True)

    def grads(out):
        loss = (out.logits.float().log_softmax(-1)[..., :100].sum()) + out.hidden.pow(2).sum()
        g = torch.autograd.grad(loss, expert)
        return g

    fast = model(input_ids, layout, pv)
    joint, _ = model.joint_forward(input_ids, layout, pv)
    assert torch.allclose(fast.hidden, joint.hidden, atol=1e-5)
    assert torch.allclose(fast.logits, joint.logits, atol=1e-5)
    gf, gj = grads(fast), grads(model.joint_forward(input_ids, layout, pv)[0])
    for a, b in zip(gf, gj, strict=True):
        assert a.abs().sum() > 0, "expert parameter got no gradient"
        rel = ((a - b).norm() / a.norm()).item()
        assert rel < 1e-5, rel
    assert sum(p.numel() for p in expert) > 0


def test_fast_path_holds_no_autograd_graph_for_a_frozen_generalist(model):
    input_ids, layout, pv = _batch(model)
    for n, p in model.named_parameters():
        p.requires_grad_(".exp." in n or n in ("expert_norm.weight", "queries"))
    # Capture the prefix K/V the expert reads: they must carry no graph when the generalist is frozen.
    seen = []
    orig = model.expert

    def spy(hq, q_layout, prefix):
        seen.extend(k for kv in prefix.kv for k in kv)
        return orig(hq, q_layout, prefix)

    model.expert = spy
    out = model(input_ids, layout, pv)
    assert out.hidden.requires_grad
    assert seen and all(not t.requires_grad for t in seen)
    # With a trainable generalist (the 'generalist' ablation), the prefix keeps its graph.
    for p in model.parameters():
        p.requires_grad_(True)
    seen.clear()
    model(input_ids, layout, pv)
    assert any(t.requires_grad for t in seen)


def test_queries_never_leak_into_the_generalist(model):
    input_ids, layout, pv = _batch(model)
    B, Q, D = input_ids.shape[0], model.config.num_queries, model.config.hidden_size
    with torch.no_grad():
        out_a, gen_a = model.joint_forward(input_ids, layout, pv, queries=torch.randn(B, Q, D))
        out_b, gen_b = model.joint_forward(input_ids, layout, pv, queries=torch.randn(B, Q, D) * 3)
    assert torch.equal(gen_a, gen_b)
    assert not torch.allclose(out_a.hidden, out_b.hidden)


def _layout(seg, causal, valid):
    seg = torch.tensor([seg])
    valid = torch.tensor([valid])
    return TokenLayout(seg, torch.tensor([causal]), valid, (valid.long().cumsum(1) - 1).clamp(min=0))


def test_segment_mask_rules():
    # pad | text text | image image | text | query query
    lay = _layout(
        [0, 0, 0, 1, 1, 2, 3, 3],
        [True, True, True, False, False, True, False, False],
        [False, True, True, True, True, True, True, True],
    )
    m = dense_mask(lay)[0, 0]
    assert m[1, 1] and not m[1, 2]  # text is causal
    assert m[3, 4] and m[4, 3]  # image is bidirectional inside
    assert m[3, 1] and not m[2, 3]  # image sees earlier text; text never sees a later segment
    assert m[6, 7] and m[7, 1] and m[6, 5]  # queries see each other and everything before
    assert not m[5, 6] and not m[4, 6]  # nothing before the queries sees them
    assert not m[1:, 0].any() and m[0, 0]  # padding is invisible, and only sees itself
    # Rows from an offset are the same rows of the full mask (the fast path's expert mask).
    assert torch.equal(dense_mask(lay, q_offset=6)[0, 0], m[6:])


def test_flex_block_mask_matches_dense_sdpa():
    from torch.nn.attention.flex_attention import flex_attention

    lay = _layout(
        [0] * 3 + [1] * 140 + [2] * 5 + [3] * 16,
        [True] * 3 + [False] * 140 + [True] * 5 + [False] * 16,
        [False] * 2 + [True] * 162,
    )
    T = lay.shape[1]
    q, k, v = torch.randn(1, 4, T, 8), torch.randn(1, 2, T, 8), torch.randn(1, 2, T, 8)
    dense = torch.nn.functional.scaled_dot_product_attention(
        q, k, v, attn_mask=dense_mask(lay), enable_gqa=True
    )
    flex = flex_attention(q, k, v, block_mask=block_mask(lay).block_mask, enable_gqa=True)
    assert torch.allclose(dense, flex, atol=1e-5)
    # the mask_mod itself is the single source: evaluating it gives the dense mask
    mod = segment_mask_mod(lay)
    assert bool(mod(torch.tensor(0), torch.tensor(0), torch.tensor(145), torch.tensor(160))) is False
    assert bool(mod(torch.tensor(0), torch.tensor(0), torch.tensor(160), torch.tensor(145))) is True


def test_flex_backend_forward_equals_sdpa_backend():
    m = MoTVLA.from_preset("debug").eval()
    input_ids, layout, pv = _batch(m)
    with torch.no_grad():
        a = m(input_ids, layout, pv)
        m.config.attn_backend = "flex"
        b = m(input_ids, layout, pv)
    assert torch.allclose(a.hidden, b.hidden, atol=1e-5)


# ---------------------------------------------------------------------------------------------- state token


@pytest.fixture
def state_model():
    return _perturbed(state_dim=5)


def test_state_token_fast_path_equals_joint_reference_and_never_reaches_the_generalist(state_model):
    m = state_model
    input_ids, layout, pv = _batch(m)
    state = torch.randn(2, 5)
    has = torch.tensor([True, False])
    for n, p in m.named_parameters():
        p.requires_grad_(
            ".exp." in n or n in ("expert_norm.weight", "queries") or n.startswith("state_encoder.")
        )
    trained = [p for p in m.parameters() if p.requires_grad]
    fast = m(input_ids, layout, pv, state=state, has_state=has)
    joint, gen = m.joint_forward(input_ids, layout, pv, state=state, has_state=has)
    assert fast.hidden.shape == (2, m.config.num_queries, m.config.hidden_size)  # the queries only
    torch.testing.assert_close(fast.hidden, joint.hidden, atol=1e-5, rtol=0)
    gf = torch.autograd.grad(fast.hidden.pow(2).sum(), trained, allow_unused=True)
    gj = torch.autograd.grad(joint.hidden.pow(2).sum(), trained, allow_unused=True)
    names = [n for n, p in m.named_parameters() if p.requires_grad]
    for n, a, b in zip(names, gf, gj, strict=True):
        assert a is not None and a.abs().sum() > 0, n  # state_encoder.null too: row 1 uses the null token
        rel = ((a - b).norm() / a.norm()).item()
        assert rel < 1e-5, (n, rel)
    with torch.no_grad():
        other = m(input_ids, layout, pv, state=state * 3 + 1, has_state=has)
        _, gen2 = m.joint_forward(input_ids, layout, pv, state=state * 3 + 1, has_state=has)
    assert not torch.allclose(other.hidden[0], fast.hidden[0].detach())  # the state is read ...
    assert torch.equal(other.hidden[1], fast.hidden[1].detach())  # ... only where has_state says so
    assert torch.equal(gen, gen2)  # and the generalist never sees it


def test_state_scaling_and_bad_states_are_named(state_model):
    m = state_model
    enc = m.state_encoder
    enc.set_stats({"min": [0, -1, 2, 0, 0], "max": [1, 1, 2, 10, 4]})
    x = enc.normalize(torch.tensor([[0.0, -1, 2, 10, 2], [1, 1, 2, 0, 100]]))
    torch.testing.assert_close(
        x, torch.tensor([[-1.0, -1, 0, 1, 0], [1, 1, 0, -1, 2]])
    )  # constant -> 0, clipped
    with pytest.raises(ValueError, match="state_dim=5"):
        enc.set_stats({"min": [0] * 4, "max": [1] * 4})
    input_ids, layout, pv = _batch(m)
    with pytest.raises(ValueError, match=r"state must be \(B=2, state_dim=5\)"):
        m(input_ids, layout, pv, state=torch.zeros(2, 4))
    with pytest.raises(ValueError, match="NaN or inf"):
        m(input_ids, layout, pv, state=torch.full((2, 5), float("nan")))
    plain = MoTVLA.from_preset("debug")
    with pytest.raises(ValueError, match="no state token"):
        plain(input_ids, layout, pv, state=torch.zeros(2, 5))
    # fast_reason takes one (S,) state per prompt; without one the null token stands in
    s = m.config.vision.image_size
    img = np.zeros((s, s, 3), np.uint8)
    assert len(m.fast_reason("Pick up the cube.", img, state=np.ones(5)).text) == 1
    assert len(m.fast_reason("Pick up the cube.", img).text) == 1


def test_state_statistics_travel_with_the_model(state_model, tmp_path):
    state_model.state_encoder.set_stats({"min": [0] * 5, "max": [1, 2, 3, 4, 5]})
    back = MoTVLA.from_pretrained(state_model.save_pretrained(tmp_path / "m"))
    assert bool(back.state_encoder.has_stats)
    assert torch.equal(back.state_encoder.scale, state_model.state_encoder.scale)
    assert "state" in back.parameter_groups() and back.parameter_groups()["state"]


def test_a_state_token_without_statistics_warns_once():
    import warnings

    m = MoTVLA.from_preset("debug", state_dim=5).eval()
    input_ids, layout, pv = _batch(m)
    with pytest.warns(UserWarning, match="no scaling statistics"):
        m(input_ids, layout, pv, state=torch.zeros(2, 5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m(input_ids, layout, pv, state=torch.zeros(2, 5))  # once per model
        fresh = MoTVLA.from_preset("debug", state_dim=5).eval()
        fresh.state_encoder.set_stats({"min": [0] * 5, "max": [1] * 5})
        fresh(input_ids, layout, pv, state=torch.zeros(2, 5))  # scaled: nothing to warn about
