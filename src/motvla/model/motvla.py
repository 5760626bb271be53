"""MoTVLA: the reasoning backbone (:class:`motvla.model.backbone.MoTBackbone`) with its tokenizer and prompt
format, and the reasoning API of the paper.

Fast reasoning = one fast-path forward; the expert's logits at the query positions are the answer (token-wise
prediction, argmax up to the first EOS). Slow reasoning = generalist-only autoregressive generation with a KV
cache. Building and persistence (HF Qwen2, SigLIP, BAGEL, motvla's own directory) are
:mod:`motvla.model.loading`'s; these classmethods call it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from motvla.core.errors import ConfigError
from motvla.model import loading
from motvla.model.backbone import (  # noqa: F401 - FastOutput, KVCache re-exported
    FastOutput,
    KVCache,
    MoTBackbone,
)
from motvla.model.config import MoTVLAConfig
from motvla.model.masks import TokenLayout, append_layout
from motvla.model.prompting import IMAGE_PLACEHOLDER, Message, PromptEncoder, collate, load_tokenizer


@dataclass
class FastReasoning:
    """Result of :meth:`MoTVLA.fast_reason`."""

    text: list[str]
    token_ids: torch.Tensor
    """(B, Q) argmax token of every query."""
    hidden: torch.Tensor
    """(B, Q, D) h^DE, the conditioning of the action expert."""
    mask: torch.Tensor
    """(B, Q) bool: queries up to and including the first EOS (all True if none)."""


@dataclass
class SlowReasoning:
    """Result of :meth:`MoTVLA.slow_reason`."""

    text: list[str]
    token_ids: list[list[int]]
    """Generated ids per prompt, EOS excluded."""


class MoTVLA(MoTBackbone):
    """The backbone with its tokenizer and prompt format: what users reason with and the stages train.

    Build with :meth:`from_preset` (random init), :meth:`from_generalist` (a local HF Qwen2/Qwen2.5
    directory), :meth:`from_bagel` or :meth:`from_pretrained` (a directory written by
    :meth:`save_pretrained`). ``MoTVLA(config)`` without a tokenizer takes the embedded Qwen2 tokenizer.
    """

    def __init__(self, config: MoTVLAConfig, tokenizer: Any = None) -> None:
        tokenizer = tokenizer if tokenizer is not None else load_tokenizer()
        n_img = config.vision.num_image_tokens if config.vision is not None else 0
        prompts = PromptEncoder(tokenizer, n_img, fmt=config.prompt_format)
        if len(tokenizer) > config.vocab_size:
            raise ConfigError(
                f"the tokenizer has {len(tokenizer)} tokens but vocab_size={config.vocab_size}; "
                "use a vocab_size at least as large as the tokenizer."
            )
        super().__init__(config, image_token_id=prompts.image_pad)
        self.tokenizer = tokenizer
        self.prompts = prompts

    # ------------------------------------------------------------------ building and persistence

    @classmethod
    def from_preset(cls, name: str, tokenizer: Any = None, **overrides: Any) -> MoTVLA:
        """Random init of the named preset (see ``motvla.model.config.PRESETS``), expert mirrored."""
        return loading.from_preset(cls, name, tokenizer, **overrides)

    @classmethod
    def from_generalist(
        cls,
        hf_dir: str | os.PathLike,
        vision_dir: str | os.PathLike | None = None,
        tokenizer_dir: str | os.PathLike | None = None,
        **overrides: Any,
    ) -> MoTVLA:
        """A local HF Qwen2/Qwen2.5 directory (+ an optional SigLIP one); see :func:`loading.from_generalist`."""
        return loading.from_generalist(cls, hf_dir, vision_dir, tokenizer_dir, **overrides)

    @classmethod
    def from_bagel(cls, bagel_dir: str | os.PathLike, **overrides: Any) -> MoTVLA:
        """A local BAGEL checkpoint directory, read as BAGEL's loaders read it; see :func:`loading.from_bagel`."""
        return loading.from_bagel(cls, bagel_dir, **overrides)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, merge_lora: bool = False, **overrides: Any) -> MoTVLA:
        """A directory written by :meth:`save_pretrained` (strict: every key must match), with its LoRA adapters
        if it has them (``merge_lora``: folded into the expert's weights)."""
        return loading.from_pretrained(cls, path, merge_lora, **overrides)

    def save_pretrained(self, path: str | os.PathLike, merge_lora: bool = False) -> Path:
        """Writes ``config.json``, ``model.safetensors`` and the tokenizer files to ``path`` (atomically per file);
        LoRA adapters go in peft's adapter files beside the base weights, or merged (``merge_lora``)."""
        return loading.save_pretrained(self, path, merge_lora)

    # ------------------------------------------------------------------ user-facing reasoning

    def encode(
        self, prompt: str | list[str] | list[Message] | list[list[Message]], images: Any = None
    ) -> tuple[torch.Tensor, TokenLayout, torch.Tensor | None]:
        """Prompts (+ images) -> ``input_ids`` (B, T) left-padded, layout, ``pixel_values`` (N, 3, S, S)."""
        convs = _as_conversations(prompt)
        per_conv = _split_images(images, len(convs))
        encoded = []
        flat_images = []
        for i, (conv, imgs) in enumerate(zip(convs, per_conv, strict=True)):
            n_ph = sum(m["content"].count(IMAGE_PLACEHOLDER) for m in conv)
            if imgs and n_ph == 0:
                # No placeholder: the images go first in the last user message (the common case).
                conv = [dict(m) for m in conv]
                last_user = max(j for j, m in enumerate(conv) if m["role"] == "user")
                conv[last_user]["content"] = IMAGE_PLACEHOLDER * len(imgs) + conv[last_user]["content"]
                n_ph = len(imgs)
            if n_ph != len(imgs):
                raise ConfigError(
                    f"prompt {i} has {n_ph} {IMAGE_PLACEHOLDER} placeholder(s) but {len(imgs)} image(s); give one "
                    "image per placeholder."
                )
            encoded.append(self.prompts.encode(conv))
            flat_images.extend(imgs)
        input_ids, layout = collate(encoded, self.prompts.pad_id)
        pixel_values = None
        if flat_images:
            if self.vision is None:
                raise ConfigError("images were given but this model has no vision tower (vision=None).")
            pixel_values = self.vision.preprocess(flat_images)
        dev = self.embed_tokens.weight.device
        pv = None if pixel_values is None else pixel_values.to(dev)
        return input_ids.to(dev), layout.to(dev), pv

    @torch.no_grad()
    def fast_reason(
        self,
        task_prompt: str | list[str] | list[Message],
        images: Any = None,
        state: Any = None,
        has_state: torch.Tensor | None = None,
    ) -> FastReasoning:
        """Fast reasoning: one forward; the domain expert's token-wise prediction at the queries.

        Args:
            task_prompt: a prompt, a batch of prompts, or a conversation (list of messages).
            images: one image, or a list (one entry per prompt, each an image or a list of images).
            state: the raw robot state for the state token (models with ``state_dim > 0``): (S,) for one
                prompt or (B, S), array or tensor. None gives the null token (no robot).
            has_state: (B,) bool, the rows whose ``state`` is real (the others get the null token).
        """
        input_ids, layout, pixel_values = self.encode(task_prompt, images)
        if state is not None:
            state = torch.as_tensor(state, dtype=torch.float32, device=input_ids.device)
            state = state.reshape(1, -1) if state.ndim == 1 else state
        out = self.forward(input_ids, layout, pixel_values, state=state, has_state=has_state)
        # max().indices: the same token as argmax, 4x faster than argmax over a bf16 vocabulary on CPU
        ids = out.logits.max(-1).indices
        texts, mask = self.decode_queries(ids)
        return FastReasoning(text=texts, token_ids=ids, hidden=out.hidden, mask=mask)

    def decode_queries(self, ids: torch.Tensor) -> tuple[list[str], torch.Tensor]:
        """Token-wise predictions ``ids`` (B, Q) -> the text of each row (its tokens before the first EOS) and
        the validity mask (B, Q): queries up to and including the first EOS."""
        is_eos = torch.zeros_like(ids, dtype=torch.bool)
        for e in self.prompts.eos_ids:
            is_eos |= ids == e
        before = is_eos.long().cumsum(1) - is_eos.long()
        mask = before == 0
        texts = []
        for b in range(ids.shape[0]):
            row = ids[b][mask[b] & ~is_eos[b]].tolist()
            texts.append(self.tokenizer.decode(row, skip_special_tokens=True))
        return texts, mask

    @torch.no_grad()
    def slow_reason(
        self,
        prompt: str | list[str] | list[Message] | list[list[Message]],
        images: Any = None,
        max_new_tokens: int = 16,
        do_sample: bool = False,
        temperature: float = 1.0,
        top_p: float = 1.0,
        generator: torch.Generator | None = None,
        stop_at_eos: bool = True,
        on_token: Callable[[int], None] | None = None,
    ) -> SlowReasoning:
        """Slow reasoning: generalist-only autoregressive generation with a KV cache (dialogue mode).

        A conversation (list of messages with earlier assistant turns) gives multi-turn dialogue. ``on_token`` is
        called with each generated token id as it is picked (one prompt only): streaming, e.g. ``motvla chat``.
        """
        if max_new_tokens < 1:
            raise ConfigError(f"max_new_tokens must be >= 1, got {max_new_tokens}.")
        input_ids, layout, pixel_values = self.encode(prompt, images)
        if on_token is not None and input_ids.shape[0] != 1:
            raise ConfigError(f"on_token streams one prompt's tokens; got a batch of {input_ids.shape[0]}")
        self.check_length(input_ids.shape[1] + max_new_tokens, "prompt + max_new_tokens")
        B = input_ids.shape[0]
        cache = KVCache()
        h = self.generalist(self.embed(input_ids, pixel_values), layout, cache)
        logits = self.lm_head(self.norm(h[:, -1]))
        eos = torch.tensor(self.prompts.eos_ids, device=input_ids.device)
        done = torch.zeros(B, dtype=torch.bool, device=input_ids.device)
        out: list[list[int]] = [[] for _ in range(B)]
        for step in range(max_new_tokens):
            nxt = _pick(logits, do_sample, temperature, top_p, generator)
            hit = torch.isin(nxt, eos)
            for b in range(B):
                if not done[b] and not (stop_at_eos and hit[b]):
                    out[b].append(int(nxt[b]))
                    if on_token is not None:
                        on_token(out[b][-1])
            if stop_at_eos:
                done |= hit
                if bool(done.all()):
                    break
            if step == max_new_tokens - 1:
                break
            new_layout = append_layout(cache.layout, 1, causal=True, new_segment=False)
            h = self.generalist(self.embed_tokens(nxt[:, None]), new_layout, cache)
            logits = self.lm_head(self.norm(h[:, -1]))
        texts = [self.tokenizer.decode(ids, skip_special_tokens=True) for ids in out]
        return SlowReasoning(text=texts, token_ids=out)

    # ------------------------------------------------------------------ persistence


def _pick(logits: torch.Tensor, do_sample: bool, temperature: float, top_p: float, generator) -> torch.Tensor:
    if not do_sample:
        return logits.max(-1).indices
    if temperature <= 0:
        raise ConfigError(f"temperature must be > 0 when sampling, got {temperature}.")
    probs = torch.softmax(logits.float() / temperature, -1)
    if top_p < 1.0:
        sorted_p, idx = probs.sort(-1, descending=True)
        keep = sorted_p.cumsum(-1) - sorted_p < top_p
        sorted_p = sorted_p * keep
        probs = torch.zeros_like(probs).scatter(-1, idx, sorted_p)
    return torch.multinomial(probs / probs.sum(-1, keepdim=True), 1, generator=generator)[:, 0]


def _as_conversations(prompt: Any) -> list[list[Message]]:
    if isinstance(prompt, str):
        return [[{"role": "user", "content": prompt}]]
    if isinstance(prompt, list) and prompt:
        if all(isinstance(p, str) for p in prompt):
            return [[{"role": "user", "content": p}] for p in prompt]
        if all(isinstance(p, dict) for p in prompt):
            return [list(prompt)]
        if all(isinstance(p, list) for p in prompt):
            return [list(p) for p in prompt]
    raise ConfigError(
        "a prompt must be a str, a list of str (a batch), a list of messages {'role', 'content'} (one "
        f"conversation) or a list of such lists; got {type(prompt).__name__}: {str(prompt)[:80]!r}"
    )


def _split_images(images: Any, batch: int) -> list[list[Any]]:
    if images is None:
        return [[] for _ in range(batch)]
    if not isinstance(images, list | tuple):
        images = [images]
    if batch == 1 and not (len(images) == 1 and isinstance(images[0], list | tuple)):
        return [list(images)]
    if len(images) != batch:
        raise ConfigError(
            f"{len(images)} image entries for {batch} prompts; give one entry (image or list) per prompt."
        )
    return [list(i) if isinstance(i, list | tuple) else ([] if i is None else [i]) for i in images]
