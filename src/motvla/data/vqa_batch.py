"""Stage-1 batches: :class:`motvla.data.vqa.VQAEncoder` examples -> padded numpy arrays (the batch layout is in
:mod:`motvla.data.vqa`'s docstring), in two halves: :func:`pack_batch` in the loader worker (few bytes through
the pipe), :func:`unpack_batch` in the main process."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from motvla.core.errors import DataError
from motvla.model.masks import TokenLayout
from motvla.model.vision import normalize_uint8

IGNORE = -100
"""The target of positions that carry no loss."""


def bucket_length(longest: int, buckets: Sequence[int] | None) -> int:
    """The padded length of a batch whose longest row is ``longest``: the first bucket edge that holds it (the
    edges ascending), so that a compiled attention kernel sees a few sequence lengths and not one per batch; the
    longest row itself without buckets or past the last edge."""
    for edge in buckets or ():
        if edge >= longest:
            return edge
    return longest


def auto_buckets(max_tokens: int, smallest: int = 64) -> list[int]:
    """Powers of two from ``smallest`` up to ``max_tokens`` (which is the last edge): at most
    ``log2(max_tokens / smallest) + 1`` lengths, a row padded by less than 2x."""
    edges, e = [], smallest
    while e < max_tokens:
        edges.append(e)
        e *= 2
    return [*edges, max_tokens]


def pack_batch(
    samples: list[dict[str, Any]], pad_id: int, buckets: Sequence[int] | None = None
) -> dict[str, Any]:
    """The worker's half of :func:`collate_vqa`: the batch in few bytes, to cross the worker's pipe. ``buckets``:
    pad the rows to the first of these lengths that holds the longest (:func:`bucket_length`).

    Token ids, segments and RoPE positions as int32 (positions are carried: a prompt format may give an image
    one position), images as (N, 3, S, S) uint8, and the row and label lengths in place of ``valid`` and
    ``labels``: a few tens of kB a batch of 16 32 px samples instead of ~230 kB, and the copy through the pipe
    costs more than :func:`unpack_batch` rebuilding the rest.
    """
    B = len(samples)
    fast = [s["mode"] == "fast" for s in samples]
    n_labels = [0 if f else len(s["answer_ids"]) for s, f in zip(samples, fast, strict=True)]
    lens = [len(s["enc"].ids) + n for s, n in zip(samples, n_labels, strict=True)]
    T = bucket_length(max(lens), buckets)
    # Each row is [padding, prompt, answer (slow samples: labels, in the prompt's last segment, causal)]:
    # the rows' pieces, joined by one concatenate per array.
    pad = np.full(T, pad_id, dtype=np.int32)
    zeros = np.zeros(T, dtype=np.int32)
    ones = np.ones(T, dtype=bool)
    id_parts: list[np.ndarray] = []
    seg_parts: list[np.ndarray] = []
    causal_parts: list[np.ndarray] = []
    pos_parts: list[np.ndarray] = []
    for s, n, m in zip(samples, lens, n_labels, strict=True):
        enc = s["enc"]
        id_parts += (pad[: T - n], enc.ids)
        seg_parts += (zeros[: T - n], enc.segment)
        causal_parts += (ones[: T - n], enc.causal)
        pos_parts += (zeros[: T - n], enc.position)
        if m:
            id_parts.append(s["answer_ids"])
            seg_parts.append(np.full(m, enc.segment[-1], dtype=np.int32))
            causal_parts.append(ones[:m])
            last = int(enc.position[-1]) if len(enc.position) else -1
            pos_parts.append(np.arange(last + 1, last + 1 + m, dtype=np.int32))
    input_ids = np.concatenate(id_parts).reshape(B, T)
    segment = np.concatenate(seg_parts).reshape(B, T)
    causal = np.concatenate(causal_parts).reshape(B, T)
    position = np.concatenate(pos_parts).reshape(B, T)
    state = has_state = None
    if any(s["state"] is not None for s in samples):
        dim = next(len(s["state"]) for s in samples if s["state"] is not None)
        has_state = np.asarray([s["state"] is not None for s in samples])
        state = np.zeros((B, dim), dtype=np.float32)
        for i, s in enumerate(samples):
            if s["state"] is not None:
                state[i] = s["state"]
    scene = None
    if any(s.get("scene") is not None for s in samples):
        widths = {len(s["scene"]) for s in samples if s.get("scene") is not None}
        if len(widths) > 1:
            raise DataError(
                f"scene vectors of different widths {sorted(widths)} in one batch: one layout per set"
            )
        scene = np.full((B, widths.pop()), np.nan, dtype=np.float32)
        for i, s in enumerate(samples):
            if s.get("scene") is not None:
                scene[i] = s["scene"]
    pix = [s["pixel_values"] for s in samples if s["pixel_values"] is not None]
    chw = None
    if pix:  # (N, 3, S, S) in memory: normalising its (N, S, S, 3) view gives contiguous pixel values
        chw = np.empty((sum(len(p) for p in pix), 3, *pix[0].shape[1:3]), dtype=np.uint8)
        np.concatenate(pix, out=np.moveaxis(chw, 1, -1))
    return {
        "input_ids": input_ids,
        "segment": segment,
        "causal": causal,
        "position": position,
        "lengths": np.asarray(lens),
        "label_lengths": np.asarray(n_labels),
        "pixel_values": chw,
        "query_targets": np.stack([s["query_targets"] for s in samples]),
        "is_fast": np.asarray(fast),
        "state": state,
        "has_state": has_state,
        "scene": scene,
        "num_images": np.asarray(
            [0 if s["pixel_values"] is None else len(s["pixel_values"]) for s in samples]
        ),
        **{k: [s[k] for s in samples] for k in ("source", "mode", "key", "prompt", "answer")},
    }


def unpack_batch(packed: dict[str, Any]) -> dict[str, Any]:
    """The main process's half of :func:`collate_vqa`: a :func:`pack_batch` batch -> the batch."""
    input_ids = packed["input_ids"].astype(np.int64)
    T = input_ids.shape[1]
    col = np.arange(T)
    valid = col >= T - packed["lengths"][:, None]
    labels = np.full(input_ids.shape, IGNORE, dtype=np.int64)
    np.copyto(labels, input_ids, where=col >= T - packed["label_lengths"][:, None])
    chw = packed["pixel_values"]
    return {
        "input_ids": input_ids,
        "segment": packed["segment"].astype(np.int64),
        "causal": packed["causal"],
        "valid": valid,
        "position_ids": packed["position"].astype(np.int64),
        "pixel_values": None if chw is None else normalize_uint8(np.moveaxis(chw, 1, -1)),
        "query_targets": packed["query_targets"],
        "labels": labels,
        "is_fast": packed["is_fast"],
        "state": packed["state"],
        "has_state": packed["has_state"],
        "scene": packed.get("scene"),
        "num_images": packed["num_images"],
        **{k: packed[k] for k in ("source", "mode", "key", "prompt", "answer")},
    }


def collate_vqa(
    samples: list[dict[str, Any]], pad_id: int, buckets: Sequence[int] | None = None
) -> dict[str, Any]:
    """Collates :class:`VQAEncoder` examples into a batch of numpy arrays (``Loader`` makes them tensors).

    Rows are left-padded. A fast sample's row is its prompt, its answer + EOS the query targets; a slow
    sample's row is its prompt followed by its answer + EOS (the labels, continuing the prompt's last
    segment, causal). The data module runs the two halves of this in the worker and in the main
    process (:func:`pack_batch`, :func:`unpack_batch`); the batch is the same.
    """
    return unpack_batch(pack_batch(samples, pad_id, buckets))


def batch_layout(batch: dict[str, Any]) -> TokenLayout:
    """The TokenLayout of a collated batch (kept as flat tensors so Lightning moves them to the device)."""
    return TokenLayout(batch["segment"], batch["causal"], batch["valid"], batch["position_ids"])


class Collate:
    """The worker's half of :func:`collate_vqa` (the loader's ``finalize`` is the other)."""

    def __init__(self, pad_id: int, buckets: Sequence[int] | None = None) -> None:
        self.pad_id, self.buckets = pad_id, buckets

    def __call__(self, samples):
        return pack_batch(samples, self.pad_id, self.buckets)
