"""LLaVA-OneVision-style JSON -> VQA shards, with the paper's filter for token-wise prediction.

Input: a JSON (or JSONL) list of items::

    {"id": "...", "image": "coco/0001.jpg" | ["a.jpg", "b.jpg"] (optional),
     "data_source": "..." (optional),
     "conversations": [{"from": "human", "value": "<image>\\nWhat is ...?"},
                       {"from": "gpt", "value": "A cat."}, ...]}

The last human/gpt pair becomes prompt and answer; earlier turns become the conversation. An answer
whose tokens (plus EOS) fit into ``max_answer_tokens`` (the number of queries) is a ``fast`` sample;
a longer one becomes a ``slow`` sample or is filtered out (``long_answers``), as the paper curates
LLaVA-OV for token-wise prediction. Every item is used or filtered with a counted reason.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from motvla.core.errors import DataError, MissingPathError
from motvla.data.formats import VQASample
from motvla.data.shards import Skip

ROLES = {"human": "user", "user": "user", "gpt": "assistant", "assistant": "assistant", "system": "system"}


def read_items(path: str | os.PathLike) -> list[dict]:
    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"{p} not found: pass the LLaVA-OneVision JSON (or JSONL) annotation file.")
    text = p.read_text()
    try:
        items = json.loads(text)
    except json.JSONDecodeError:
        try:
            items = [json.loads(line) for line in text.splitlines() if line.strip()]
        except json.JSONDecodeError as e:
            raise DataError(f"{p} is neither a JSON list nor JSON lines ({e}).") from e
    if not isinstance(items, list):
        raise DataError(f"{p} must hold a list of items, got {type(items).__name__}.")
    return items


def llava_maker(
    items: list[dict],
    image_root: str | os.PathLike,
    tokenizer,
    *,
    max_answer_tokens: int = 16,
    long_answers: Literal["slow", "drop"] = "slow",
    source: str = "llava_ov",
) -> Callable[[int], VQASample | Skip]:
    """``make(i)`` for :func:`motvla.data.shards.write_shards` over LLaVA items."""
    root = Path(image_root)

    def make(i: int) -> VQASample | Skip:
        item = items[i]
        convs = item.get("conversations")
        if not isinstance(convs, list) or len(convs) < 2:
            return Skip("no conversation (needs at least one human and one gpt turn)")
        turns = []
        for t in convs:
            role = ROLES.get(t.get("from") if isinstance(t, dict) else None)
            if role is None or not isinstance(t.get("value"), str):
                return Skip("malformed turn (needs 'from' in human/gpt and a string 'value')")
            turns.append({"role": role, "content": t["value"].strip()})
        if turns[-1]["role"] != "assistant" or turns[-2]["role"] != "user":
            return Skip("conversation does not end with a human question and a gpt answer")
        image_field = item.get("image")
        paths = (
            []
            if image_field is None
            else ([image_field] if isinstance(image_field, str) else list(image_field))
        )
        images = []
        for rel in paths:
            f = root / rel
            if not f.is_file():
                return Skip("image file not found")
            try:
                from PIL import Image

                with Image.open(f) as im:
                    images.append(np.asarray(im.convert("RGB")))
            except Exception:
                return Skip("image file not decodable")
        n_ph = sum(t["content"].count("<image>") for t in turns)
        if n_ph not in (0, len(images)):
            return Skip("number of <image> placeholders differs from the number of images")
        answer = turns[-1]["content"]
        n_tok = len(tokenizer(answer, add_special_tokens=False).input_ids) + 1  # + EOS
        mode = "fast" if n_tok <= max_answer_tokens else "slow"
        if mode == "slow" and long_answers == "drop":
            return Skip(f"answer longer than {max_answer_tokens} tokens")
        return VQASample(
            key=f"{source}-{i:08d}",
            prompt=turns[-2]["content"],
            answer=answer,
            source=str(item.get("data_source", source)),
            mode=mode,
            images=images,
            conversation=turns[:-2] or None,
        )

    return make
