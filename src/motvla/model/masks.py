"""Segment-mode attention masks: one mask function for every attention back end.

Axis legend: ``B`` batch, ``T`` tokens of the whole sequence (prefix + queries or generated tokens),
``Tq`` the rows being computed (a suffix of ``T``), ``H`` heads.

A sequence is a run of segments (text prompt, image tokens, more text, learnable queries). Each token
carries its segment index (non-decreasing along the sequence), whether its segment is causal (text)
or full (image, queries), and whether it is a real token (``valid``; left padding is not).

Rule: token q may attend to key k iff k is valid and either k's segment precedes q's, or both are in
the same segment and that segment is full or k <= q. A later segment sees earlier ones, never the
reverse. Every token also sees itself, so that padding rows never have an empty softmax.

The same :func:`segment_mask_mod` is evaluated densely (a bool tensor for SDPA) or handed to
flex-attention's ``create_block_mask``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

MaskMod = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class TokenLayout:
    """Per-token metadata of a batch of sequences, all ``(B, T)``."""

    segment: torch.Tensor
    """long: segment index, non-decreasing along T."""
    causal: torch.Tensor
    """bool: the token's segment is causal (text) rather than full (image, queries)."""
    valid: torch.Tensor
    """bool: a real token (False for padding)."""
    position_ids: torch.Tensor
    """long: RoPE positions (padding does not advance them)."""

    @property
    def shape(self) -> torch.Size:
        return self.segment.shape

    def cat(self, other: TokenLayout) -> TokenLayout:
        """This layout followed by ``other`` along T."""
        return TokenLayout(
            segment=torch.cat([self.segment, other.segment], 1),
            causal=torch.cat([self.causal, other.causal], 1),
            valid=torch.cat([self.valid, other.valid], 1),
            position_ids=torch.cat([self.position_ids, other.position_ids], 1),
        )

    def slice(self, start: int, stop: int | None = None) -> TokenLayout:
        return TokenLayout(
            segment=self.segment[:, start:stop],
            causal=self.causal[:, start:stop],
            valid=self.valid[:, start:stop],
            position_ids=self.position_ids[:, start:stop],
        )

    def to(self, device: torch.device | str) -> TokenLayout:
        return TokenLayout(
            *(t.to(device) for t in (self.segment, self.causal, self.valid, self.position_ids))
        )


def segment_mask_mod(layout: TokenLayout, q_offset: int = 0) -> MaskMod:
    """The mask as a flex-attention ``mask_mod(b, h, q_idx, kv_idx) -> bool``.

    ``q_idx`` counts rows from ``q_offset`` (the rows are ``T[q_offset:]``); ``kv_idx`` counts all of T.
    """
    segment, causal, valid = layout.segment, layout.causal, layout.valid

    def mask_mod(b: torch.Tensor, h: torch.Tensor, q_idx: torch.Tensor, kv_idx: torch.Tensor) -> torch.Tensor:
        q = q_idx + q_offset
        seg_q = segment[b, q]
        seg_k = segment[b, kv_idx]
        same_ok = (seg_k == seg_q) & (~causal[b, q] | (kv_idx <= q))
        return (valid[b, kv_idx] & ((seg_k < seg_q) | same_ok)) | (kv_idx == q)

    return mask_mod


def dense_mask(layout: TokenLayout, q_offset: int = 0) -> torch.Tensor:
    """``(B, 1, T - q_offset, T)`` bool mask (True = attend) from :func:`segment_mask_mod`."""
    B, T = layout.shape
    dev = layout.segment.device
    mod = segment_mask_mod(layout, q_offset)
    b = torch.arange(B, device=dev)[:, None, None, None]
    q = torch.arange(T - q_offset, device=dev)[None, None, :, None]
    k = torch.arange(T, device=dev)[None, None, None, :]
    return mod(b, torch.zeros((), dtype=torch.long, device=dev), q, k)


@dataclass(frozen=True)
class FlexMask:
    """A flex-attention ``BlockMask`` and whether the kernel runs compiled (:func:`motvla.model.layers.attend`)."""

    block_mask: Any
    compiled: bool


def block_mask(layout: TokenLayout, q_offset: int = 0, compiled: bool = False) -> FlexMask:
    """flex-attention ``BlockMask`` from :func:`segment_mask_mod` (same semantics as :func:`dense_mask`)."""
    from torch.nn.attention.flex_attention import create_block_mask

    B, T = layout.shape
    bm = create_block_mask(
        segment_mask_mod(layout, q_offset), B, None, T - q_offset, T, device=layout.segment.device
    )
    return FlexMask(bm, compiled)


def layout_key(layout: TokenLayout, q_offset: int) -> tuple:
    """A key equal for equal layouts (shape, offset and every token's segment, mode, validity and position): the
    block-mask cache's."""
    import hashlib

    parts = (layout.segment, layout.causal, layout.valid, layout.position_ids)
    h = hashlib.sha1(b"".join(t.detach().to("cpu", torch.int64).numpy().tobytes() for t in parts)).hexdigest()
    return (*layout.shape, q_offset, str(layout.segment.device), h)


def append_layout(layout: TokenLayout, n: int, *, causal: bool, new_segment: bool) -> TokenLayout:
    """Layout of ``n`` tokens appended after ``layout`` (generated text, or the learnable queries)."""
    B = layout.shape[0]
    dev = layout.segment.device
    last_seg = layout.segment.max(1, keepdim=True).values
    seg = (last_seg + int(new_segment)).expand(B, n)
    last_pos = layout.position_ids.max(1, keepdim=True).values
    pos = last_pos + 1 + torch.arange(n, device=dev)[None, :]
    return TokenLayout(
        segment=seg.contiguous(),
        causal=torch.full((B, n), causal, dtype=torch.bool, device=dev),
        valid=torch.ones((B, n), dtype=torch.bool, device=dev),
        position_ids=pos,
    )
