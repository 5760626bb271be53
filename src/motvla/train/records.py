"""Stage 1's held-out records, one per sample, that the reasoning metrics score (:mod:`motvla.train.callbacks.reasoning_metrics`)
and the W&B table shows: the domain expert's fast reasoning decoded from its query tokens, and the generalist's
teacher-forced slow reasoning (token accuracy only: no text metric is computed on it)."""

from __future__ import annotations

from typing import Any

import torch


def fast_records(batch, st: dict[str, Any], texts: list[str], room: int, images: int) -> list[dict[str, Any]]:
    """One record per fast-mode sample (at most ``room``), the first ``images`` with the sample's first image."""
    first_image = torch.cumsum(batch["num_images"], 0) - batch["num_images"]
    out: list[dict[str, Any]] = []
    for i in range(len(batch["source"])):
        if batch["mode"][i] != "fast" or len(out) >= room:
            continue
        out.append(
            {
                "source": batch["source"][i],
                "key": batch["key"][i],
                "prompt": batch["prompt"][i],
                "target": batch["answer"][i],
                "prediction": texts[i].strip(),
                "correct": int(st["correct"][i].sum()),
                "total": int(st["valid"][i].sum()),
                "image": first_image_of(batch, i, first_image) if len(out) < images else None,
            }
        )
    return out


def slow_records(batch, st: dict[str, Any], tokenizer, room: int) -> list[dict[str, Any]]:
    """One record per slow-mode sample (at most ``room``) of teacher-forced slow reasoning: the answer's tokens
    predicted one by one after the prompt and the answer so far (token accuracy: what greedy decoding gets right
    token by token). ``teacher_forced`` marks them: the decoded prediction of a model that copies its input is the
    target shifted by one, which reads as the target once stripped, so no text metric is computed on them."""
    out: list[dict[str, Any]] = []
    for i in range(len(batch["source"])):
        if batch["mode"][i] != "slow" or len(out) >= room:
            continue
        ids = st["pred"][i][st["valid"][i]].tolist()
        correct, total = int(st["correct"][i].sum()), int(st["valid"][i].sum())
        out.append(
            {
                "source": f"slow/{batch['source'][i]}",
                "key": batch["key"][i],
                "prompt": batch["prompt"][i],
                "target": batch["answer"][i],
                "prediction": tokenizer.decode(ids, skip_special_tokens=True).strip(),
                "correct": correct,
                "total": total,
                "nll": float(st["nll"][i]),  # summed over the answer: any change of the generalist shows here
                "exact": correct == total,  # every token right (the decoded text would not tell)
                "teacher_forced": True,
                "image": None,
            }
        )
    return out


def first_image_of(batch, i: int, first_image: torch.Tensor):
    """The first image of sample ``i`` as uint8 (H, W, 3), for the predictions table."""
    if batch["pixel_values"] is None or int(batch["num_images"][i]) == 0:
        return None
    x = batch["pixel_values"][int(first_image[i])].float()
    return ((x * 0.5 + 0.5).clamp(0, 1) * 255).byte().permute(1, 2, 0).cpu().numpy()
