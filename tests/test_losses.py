"""The chunked head + cross-entropy equals applying the head and F.cross_entropy."""

import pytest
import torch
import torch.nn.functional as F

from motvla.model.losses import linear_cross_entropy, plain_weight


def _case(N=37, D=16, V=1000, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(N, D, generator=g)
    w = torch.randn(V, D, generator=g) * 0.5
    t = torch.randint(0, V, (N,), generator=g)
    t[0], t[1] = 0, V - 1  # the first and last rows of the head, in the first and the ragged last chunk
    scale = torch.rand(N, generator=g)  # a per-token weighting, as the per-source means apply
    return h, w, t, scale


@pytest.mark.parametrize("train_head", [False, True])
def test_equals_reference_fp32(train_head):
    h, w, t, scale = _case()
    h1, w1 = h.clone().requires_grad_(), w.clone().requires_grad_(train_head)
    loss, argmax = linear_cross_entropy(h1, w1, t, chunk=96)  # 1000 = 10 chunks of 96 + a ragged 40
    (loss * scale).sum().backward()
    h2, w2 = h.clone().requires_grad_(), w.clone().requires_grad_(train_head)
    logits = h2 @ w2.T
    ref = F.cross_entropy(logits, t, reduction="none")
    (ref * scale).sum().backward()
    torch.testing.assert_close(loss, ref, atol=1e-5, rtol=1e-5)
    assert torch.equal(argmax, logits.argmax(-1))
    torch.testing.assert_close(h1.grad, h2.grad, atol=1e-5, rtol=1e-5)
    if train_head:
        torch.testing.assert_close(w1.grad, w2.grad, atol=1e-5, rtol=1e-5)
    else:
        assert w1.grad is None


def test_bf16_autocast_matches_the_autocast_head():
    h, w, t, _ = _case(N=64, D=32, V=3000)
    h1 = h.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = linear_cross_entropy(h1, w, t, chunk=512)
    loss.sum().backward()
    h2 = h.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = F.linear(h2, w)
    ref = F.cross_entropy(logits.float(), t, reduction="none")
    ref.sum().backward()
    assert loss.dtype == torch.float32
    torch.testing.assert_close(loss, ref, atol=2e-2, rtol=1e-2)  # the same bf16 logits, then fp32 softmax
    torch.testing.assert_close(h1.grad, h2.grad, atol=2e-2, rtol=5e-2)
    # and against the float32 truth, the error is bf16 rounding of the logits, not more
    exact = F.cross_entropy(h @ w.T, t, reduction="none")
    # bf16 keeps 8 significant bits: these logits (|x| < 15) round by up to 2**-5 each, and the bf16 inputs of
    # the matmul add as much again; 0.1 is about three times the worst row measured (0.03)
    assert (loss.detach() - exact).abs().max() < 0.1


def test_bad_input_is_named():
    h, w, t, _ = _case()
    with pytest.raises(ValueError, match="targets must lie in"):
        linear_cross_entropy(h, w, torch.full_like(t, -100))
    with pytest.raises(ValueError, match=r"hidden \(N, D\) and weight \(V, D\)"):
        linear_cross_entropy(h, w[:, :3], t)


def test_plain_weight_only_for_a_local_linear():
    lin = torch.nn.Linear(4, 10, bias=False)
    assert plain_weight(lin) is lin.weight
    assert plain_weight(torch.nn.Linear(4, 10)) is None  # a bias: not what the helper computes
    lin.weight.ds_id = 3  # a DeepSpeed ZeRO-3 parameter is only whole inside the module's call
    assert plain_weight(lin) is None


def test_the_cast_head_is_reused_only_for_the_same_unchanged_weight():
    from motvla.model.losses import cast_cached

    w = torch.randn(50, 8)
    a = cast_cached(w, torch.bfloat16)
    assert cast_cached(w, torch.bfloat16) is a  # cached
    with torch.no_grad():
        w.add_(1.0)  # an optimizer step on a trained head bumps the version
    b = cast_cached(w, torch.bfloat16)
    assert b is not a and torch.equal(b, w.to(torch.bfloat16))
    other = w.clone()  # same values and shape, another tensor
    assert cast_cached(other, torch.bfloat16) is not b
