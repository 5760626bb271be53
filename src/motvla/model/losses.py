"""Cross-entropy through the output head without materialising the (N, V) logits.

A tied Qwen2 head has a 152k-token vocabulary; at the debug preset it is 100x the rest of the model,
and the logits of a stage-1 batch (256 query rows x 152k) are its largest tensor. Writing them, upcasting
them to float32, taking their log-softmax and its gradient move that tensor through memory five times.
:func:`linear_cross_entropy` instead walks the vocabulary in chunks that stay in cache:

- forward: per chunk, ``h @ W_c^T`` -> running max, running sum of exponentials (an online
  log-sum-exp), running argmax and the target's logit. Only (N,) vectors survive the chunk. With a
  frozen head (stage 1's expert variant), the same pass accumulates ``sum_v exp(l_v - m) W_v`` (an online
  softmax), which gives ``dL/dh`` at the end: backward is one multiply.
- backward, when the head trains: per chunk, the logits are recomputed and turned into
  ``softmax - onehot`` (scaled by the incoming per-token gradient), which gives ``dL/dh += P_c @ W_c``
  and ``dL/dW_c = P_c^T @ h``.

The logits are computed in the autocast dtype when autocast is on (as ``nn.Linear`` would) and the
softmax statistics in float32. The result equals ``F.cross_entropy(h @ W.T, targets, reduction="none")``
(tested to float32 rounding, and to bf16 rounding under autocast).
"""

from __future__ import annotations

import weakref

import torch

DEFAULT_CHUNK = 4096
"""Vocabulary rows per chunk: a (N, 4096) float32 chunk of logits is 2 MiB at N = 128."""


def _compute_dtype(h: torch.Tensor) -> torch.dtype:
    dev = h.device.type
    if torch.is_autocast_enabled(dev):
        return torch.get_autocast_dtype(dev)
    return h.dtype


_CAST_CACHE: dict = {}


def cast_cached(weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``weight.to(dtype)``, cached while the weight is unchanged (a frozen head is cast once per run, not
    twice per step: the cast of a 152k x D head costs more than a stage-1 step's expert). The cache holds a
    weak reference to the weight itself, so a new tensor at a freed one's address never hits it."""
    if weight.dtype == dtype:
        return weight
    hit = _CAST_CACHE.get(dtype)
    if hit is not None and hit[0]() is weight and hit[1] == weight._version:
        return hit[2]
    out = weight.detach().to(dtype)
    _CAST_CACHE.clear()  # one head per process is the case this serves; never hold stale copies
    _CAST_CACHE[dtype] = (weakref.ref(weight), weight._version, out)
    return out


class _LinearCrossEntropy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, h, weight, targets, chunk, dtype):
        N, V = h.shape[0], weight.shape[0]
        hc = h.to(dtype)
        wc = cast_cached(weight, dtype)
        # A frozen head (the expert variant): dL/dh is accumulated here in the same pass, as an online
        # softmax (flash-attention style): acc = sum_v exp(l_v - m) W_v, rescaled whenever the max m grows;
        # then dL/dh = acc / s - W_target. One pass over the vocabulary for the loss and its gradient.
        online_grad = ctx.needs_input_grad[0] and not ctx.needs_input_grad[1]
        m = torch.full((N,), -float("inf"), device=h.device)
        s = torch.zeros(N, device=h.device)
        acc = torch.zeros(N, h.shape[1], device=h.device) if online_grad else None
        target_logit = torch.zeros(N, device=h.device)
        argmax = torch.zeros(N, dtype=torch.long, device=h.device)
        rows = torch.arange(N, device=h.device)
        with torch.autocast(h.device.type, enabled=False):
            for c0 in range(0, V, chunk):
                w_c = wc[c0 : c0 + chunk]
                logits = (hc @ w_c.T).float()
                cmax, carg = logits.max(-1)
                new_m = torch.maximum(m, cmax)
                rescale = torch.exp(m - new_m)
                e = torch.exp(logits - new_m[:, None])
                s = s * rescale + e.sum(-1)
                if online_grad:
                    acc = acc * rescale[:, None] + (e.to(dtype) @ w_c).float()
                argmax = torch.where(cmax > m, carg + c0, argmax)
                m = new_m
                inside = (targets >= c0) & (targets < c0 + logits.shape[1])
                idx = (targets - c0).clamp(0, logits.shape[1] - 1)
                target_logit = torch.where(inside, logits[rows, idx], target_logit)
            lse = m + torch.log(s)
            if online_grad:
                grad_unit = acc / s[:, None] - wc[targets].float()
        ctx.online, ctx.h_dtype = online_grad, h.dtype
        if online_grad:
            ctx.save_for_backward(grad_unit)
        else:
            ctx.save_for_backward(h, weight, targets, lse)
        ctx.chunk, ctx.dtype = chunk, dtype
        ctx.mark_non_differentiable(argmax)
        return lse - target_logit, argmax

    @staticmethod
    def backward(ctx, grad_loss, _grad_argmax):
        if ctx.online:
            (grad_unit,) = ctx.saved_tensors
            return (grad_unit * grad_loss.float()[:, None]).to(ctx.h_dtype), None, None, None, None
        h, weight, targets, lse = ctx.saved_tensors
        chunk, dtype = ctx.chunk, ctx.dtype
        need_h, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        N, V = h.shape[0], weight.shape[0]
        hc = h.to(dtype)
        wc = cast_cached(weight, dtype)  # the forward's cast (the head has not changed since)
        grad_h = torch.zeros(h.shape, dtype=torch.float32, device=h.device) if need_h else None
        grad_w = torch.zeros_like(weight) if need_w else None
        rows = torch.arange(N, device=h.device)
        g = grad_loss.float()[:, None]
        with torch.autocast(h.device.type, enabled=False):
            for c0 in range(0, V, chunk):
                w_c = wc[c0 : c0 + chunk]
                p = torch.exp((hc @ w_c.T).float() - lse[:, None])
                inside = (targets >= c0) & (targets < c0 + p.shape[1])
                if inside.any():
                    p[rows[inside], targets[inside] - c0] -= 1.0
                p = (p * g).to(dtype)
                if need_h:
                    grad_h += (p @ w_c).float()
                if need_w:
                    grad_w[c0 : c0 + chunk] = (p.T @ hc).to(weight.dtype)
        return (grad_h.to(h.dtype) if need_h else None), grad_w, None, None, None


def linear_cross_entropy(
    hidden: torch.Tensor, weight: torch.Tensor, targets: torch.Tensor, chunk: int = DEFAULT_CHUNK
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token ``cross_entropy(hidden @ weight.T, targets)`` and the argmax token, chunked over the vocabulary.

    Args:
        hidden: (N, D) rows to score (only rows with a target: select them first).
        weight: (V, D) output head (``lm_head.weight``); it gets a gradient if it requires one.
        targets: (N,) token ids in ``[0, V)``.
        chunk: vocabulary rows per chunk.

    Returns: (N,) float32 losses (differentiable) and (N,) argmax token ids.
    """
    if hidden.dim() != 2 or weight.dim() != 2 or hidden.shape[1] != weight.shape[1]:
        raise ValueError(
            f"hidden (N, D) and weight (V, D) expected, got {tuple(hidden.shape)} and {tuple(weight.shape)}"
        )
    if targets.shape != hidden.shape[:1]:
        raise ValueError(f"targets must be (N,) = {tuple(hidden.shape[:1])}, got {tuple(targets.shape)}")
    if targets.numel() and (int(targets.min()) < 0 or int(targets.max()) >= weight.shape[0]):
        raise ValueError(f"targets must lie in [0, {weight.shape[0]}): select the rows with a target first")
    return _LinearCrossEntropy.apply(hidden, weight, targets, chunk, _compute_dtype(hidden))


def head_cross_entropy(
    head: torch.nn.Module, hidden: torch.Tensor, targets: torch.Tensor, chunked: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token ``cross_entropy(head(hidden), targets)`` (float32) and the argmax token: through
    :func:`linear_cross_entropy` when ``chunked`` and the head's weight can be used outside its call
    (:func:`plain_weight`), else ``head`` + ``F.cross_entropy``."""
    weight = plain_weight(head) if chunked else None
    if weight is not None:
        return linear_cross_entropy(hidden, weight, targets)
    logits = head(hidden).float()
    return torch.nn.functional.cross_entropy(logits, targets, reduction="none"), logits.argmax(-1)


def plain_weight(module: torch.nn.Module) -> torch.Tensor | None:
    """The weight of a bias-free ``nn.Linear`` if it is an ordinary local tensor (so it can be used outside
    the module's forward), else None: a PEFT-wrapped head, a DeepSpeed ZeRO-3 or FSDP-sharded weight is only
    whole inside the module's own call."""
    if type(module) is not torch.nn.Linear or module.bias is not None:
        return None
    w = module.weight
    if hasattr(w, "ds_id") or type(w.data) is not torch.Tensor or w.numel() == 0:
        return None
    return w
