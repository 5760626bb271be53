"""The MoTVLA reasoning backbone: frozen-able generalist + mirrored domain expert sharing global attention.

Axis legend: ``B`` batch, ``T`` prefix tokens (chat-templated prompt with image tokens spliced in),
``Q`` learnable query tokens (``config.num_queries``), ``D`` model width, ``V`` vocabulary,
``N`` images, ``P`` image tokens per image.

Token layout of one sample: ``text | image | text | ... | [state] queries``. Text and image tokens are
routed to the generalist's weights, queries to the domain expert's (routing by segment, as in BAGEL's MoT
layer). With ``config.state_dim > 0`` a proprioceptive state token (:mod:`motvla.model.state`) opens the
queries' segment, on the expert's side too.
No generalist token attends to a query, so two implementations compute the same thing:

- the fast path (:meth:`MoTVLA.forward`): the generalist runs over the prefix once, keeping each
  layer's keys/values (without autograd when the generalist is frozen), then the expert runs over the
  queries only, its layer ``i`` attending to [generalist K/V of layer i ; its own K/V]. Training and
  inference use this.
- the joint reference (:meth:`MoTVLA.joint_forward`): one packed pass over [prefix ; queries] with
  per-token routing and the full segment mask. It is the test oracle.

Fast reasoning = one fast-path forward; the expert's logits at the query positions are the answer
(token-wise prediction, argmax up to the first EOS). Slow reasoning = generalist-only autoregressive
generation with a KV cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers.models.qwen2.modeling_qwen2 import Qwen2RMSNorm, Qwen2RotaryEmbedding

from motvla.model import weights as W
from motvla.model.config import MoTVLAConfig, VisionConfig, preset
from motvla.model.layers import KV, MoTLayer, attend
from motvla.model.masks import TokenLayout, block_mask, dense_mask
from motvla.model.prompting import (
    IMAGE_PLACEHOLDER,
    Message,
    PromptEncoder,
    append_layout,
    collate,
    load_tokenizer,
)
from motvla.model.state import StateEncoder
from motvla.model.vision import VisionTower

FORMAT_VERSION = 1


@dataclass
class FastOutput:
    """Domain-expert outputs at the query positions."""

    hidden: torch.Tensor
    """(B, Q, D) final hidden states of the expert (after its final norm): h^DE."""
    logits: torch.Tensor | None
    """(B, Q, V) token-wise predictions (None when not asked for)."""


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


class KVCache:
    """Per-layer keys/values (B, G, S, d) of the tokens seen so far, with their layout."""

    def __init__(self) -> None:
        self.kv: list[KV] = []
        self.layout: TokenLayout | None = None

    @property
    def length(self) -> int:
        return 0 if self.layout is None else self.layout.shape[1]

    def update(self, i: int, k: torch.Tensor, v: torch.Tensor) -> KV:
        if i == len(self.kv):
            self.kv.append((k, v))
        else:
            pk, pv = self.kv[i]
            self.kv[i] = (torch.cat([pk, k], 2), torch.cat([pv, v], 2))
        return self.kv[i]


class MoTVLA(nn.Module):
    """Generalist (Qwen2-style) + mirrored domain expert + learnable queries + SigLIP vision tower.

    Build with :meth:`from_preset` (random init), :meth:`from_generalist` (a local HF Qwen2/Qwen2.5
    directory), :meth:`from_bagel` or :meth:`from_pretrained` (a directory written by
    :meth:`save_pretrained`).
    """

    def __init__(self, config: MoTVLAConfig, tokenizer: Any = None) -> None:
        super().__init__()
        self.config = config
        qcfg = config.to_qwen2()
        D = config.hidden_size
        self.embed_tokens = nn.Embedding(config.vocab_size, D)
        self.layers = nn.ModuleList(
            MoTLayer(qcfg, i, config.generalist_qk_norm, config.expert_has_qk_norm)
            for i in range(config.num_hidden_layers)
        )
        self.norm = Qwen2RMSNorm(D, eps=config.rms_norm_eps)
        self.expert_norm = Qwen2RMSNorm(D, eps=config.rms_norm_eps)
        self.lm_head = nn.Linear(D, config.vocab_size, bias=False)
        if config.tie_word_embeddings:
            self.lm_head.weight = self.embed_tokens.weight
        self.rotary_emb = Qwen2RotaryEmbedding(qcfg)
        self.queries = nn.Parameter(torch.empty(config.num_queries, D))
        self.vision = VisionTower(config.vision, D) if config.vision is not None else None
        self.state_encoder = StateEncoder(config.state_dim, D) if config.state_dim > 0 else None
        self.tokenizer = tokenizer if tokenizer is not None else load_tokenizer()
        n_img = config.vision.num_image_tokens if config.vision is not None else 0
        self.prompts = PromptEncoder(self.tokenizer, n_img, fmt=config.prompt_format)
        if len(self.tokenizer) > config.vocab_size:
            raise ValueError(
                f"the tokenizer has {len(self.tokenizer)} tokens but vocab_size={config.vocab_size}; "
                "use a vocab_size at least as large as the tokenizer."
            )
        self.init_weights()

    # ------------------------------------------------------------------ construction

    def init_weights(self) -> None:
        """Random initialisation (the vision encoder keeps transformers' own SigLIP init).

        ========================== ===========================
        parameter                  init
        ========================== ===========================
        Linear weights             normal(0, 0.02)
        token embeddings (+ head)  normal(0, D ** -0.5)
        Linear biases              0
        RMSNorm weights (incl. QK) 1
        queries, state null token  normal(0, 0.02)
        ========================== ===========================

        Embeddings scale with the width so that a (tied) output head gives logits of a useful range at any
        width: with 0.02 at D = 64 the logits of a 152k vocabulary span about +-1.3 and token-wise
        prediction cannot become confident.
        """
        if self.queries.is_meta:
            return
        std = 0.02
        for name, m in self.named_modules():
            if name.startswith("vision.encoder"):
                continue
            if isinstance(m, nn.Linear):
                head = m is self.lm_head
                nn.init.normal_(m.weight, std=self.config.hidden_size**-0.5 if head else std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=self.config.hidden_size**-0.5)
            elif isinstance(m, Qwen2RMSNorm):
                nn.init.ones_(m.weight)
        nn.init.normal_(self.queries, std=std)
        if self.state_encoder is not None:
            nn.init.normal_(self.state_encoder.null, std=std)

    @classmethod
    def from_preset(cls, name: str, tokenizer: Any = None, **overrides: Any) -> MoTVLA:
        """Random init of the named preset (see ``motvla.model.config.PRESETS``), expert mirrored."""
        model = cls(preset(name, **overrides), tokenizer=tokenizer)
        model.mirror_expert()
        return model

    @torch.no_grad()
    def mirror_expert(self) -> None:
        """Copies every decoder weight of the generalist into the domain expert (and its final norm).

        Right after this call the expert computes the same function as the generalist on the same tokens
        (unless their QK-norm settings differ, which is warned about).
        """
        gen_qk, exp_qk = self.config.generalist_qk_norm, self.config.expert_has_qk_norm
        if gen_qk != exp_qk:
            warnings.warn(
                f"generalist_qk_norm={gen_qk} but expert_qk_norm={exp_qk}: the expert's QK-norm "
                f"{'starts at identity scale' if exp_qk else 'is not mirrored'}, so the expert does not start "
                "as an exact copy of the generalist.",
                stacklevel=2,
            )
        for layer in self.layers:
            src = layer.gen.state_dict()
            dst = layer.exp.state_dict()
            for k, v in dst.items():
                if k in src:
                    v.copy_(src[k])
        self.expert_norm.weight.copy_(self.norm.weight)

    # ------------------------------------------------------------------ groups and freezing helpers

    def parameter_groups(self) -> dict[str, list[str]]:
        """Parameter names by component: generalist, expert, queries, vision, connector, state (the state token's
        encoder; empty without one)."""
        groups: dict[str, list[str]] = {k: [] for k in COMPONENTS}
        for name, _ in self.named_parameters():
            groups[_component(name)].append(name)
        return groups

    def _generalist_needs_grad(self) -> bool:
        if not torch.is_grad_enabled():
            return False
        return any(p.requires_grad for n, p in self.named_parameters() if _component(n) not in EXPERT_SIDE)

    # ------------------------------------------------------------------ core computation

    def _mask(self, layout: TokenLayout, q_offset: int, rows: int):
        backend = self.config.attn_backend
        if backend == "auto":
            backend = "flex" if layout.segment.device.type == "cuda" else "sdpa"
        # Single-token decode steps are cheaper with a dense row than with a block mask.
        if backend == "flex" and rows > 1:
            return block_mask(layout, q_offset)
        return dense_mask(layout, q_offset)

    def embed(self, input_ids: torch.Tensor, pixel_values: torch.Tensor | None = None) -> torch.Tensor:
        """Token embeddings (B, T, D) with the vision tower's tokens written at the image-pad positions."""
        h = self.embed_tokens(input_ids)
        img = input_ids == self.prompts.image_pad
        n_pad = int(img.sum())
        if n_pad == 0:
            if pixel_values is not None and len(pixel_values):
                raise ValueError(
                    f"{len(pixel_values)} image(s) given but the prompt has no {IMAGE_PLACEHOLDER} placeholder."
                )
            return h
        if self.vision is None:
            raise ValueError(
                "the prompt contains image tokens but this model has no vision tower (vision=None)."
            )
        P = self.config.vision.num_image_tokens
        n_img = 0 if pixel_values is None else pixel_values.shape[0]
        if n_pad != n_img * P:
            raise ValueError(
                f"the prompts hold {n_pad // P} image placeholder(s) but {n_img} image(s) were given; give one "
                f"image per {IMAGE_PLACEHOLDER}."
            )
        feats = self.vision(pixel_values.to(h.dtype))
        return h.masked_scatter(img[..., None], feats.to(h.dtype))

    def generalist(
        self, h: torch.Tensor, layout: TokenLayout, cache: KVCache | None = None, need_output: bool = True
    ) -> torch.Tensor | None:
        """Generalist over new tokens ``h`` (B, T, D) after those in ``cache``; returns (B, T, D) pre-norm.

        Appends each layer's K/V to ``cache``. With ``need_output=False`` the last layer's output is
        skipped (only the K/V are wanted: the fast path's prefix pass).
        """
        past = cache.layout if cache is not None else None
        full = layout if past is None else past.cat(layout)
        offset = 0 if past is None else past.shape[1]
        mask = self._mask(full, offset, h.shape[1])
        rope = self.rotary_emb(h, layout.position_ids)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            q, k, v = layer.gen.qkv(h, rope)
            if cache is not None:
                k, v = cache.update(i, k, v)
            if i == last and not need_output:
                h = None
                break
            h = layer.gen.finish(h, attend(q, k, v, mask))
        if cache is not None:
            cache.layout = full
        return h

    def expert(self, hq: torch.Tensor, q_layout: TokenLayout, prefix: KVCache) -> torch.Tensor:
        """Domain expert over query states ``hq`` (B, Q, D) attending to ``prefix`` K/V; returns (B, Q, D) pre-norm."""
        full = prefix.layout.cat(q_layout)
        mask = self._mask(full, prefix.length, hq.shape[1])
        rope = self.rotary_emb(hq, q_layout.position_ids)
        for i, layer in enumerate(self.layers):
            q, k, v = layer.exp.qkv(hq, rope)
            pk, pv = prefix.kv[i]
            k = torch.cat([pk.to(k.dtype), k], 2)
            v = torch.cat([pv.to(v.dtype), v], 2)
            hq = layer.exp.finish(hq, attend(q, k, v, mask))
        return hq

    def query_layout(self, layout: TokenLayout) -> TokenLayout:
        """Layout of the expert's tokens after a prefix (the state token, if any, and the Q queries): one new
        full segment, positions continuing."""
        return append_layout(layout, self.config.num_expert_tokens, causal=False, new_segment=True)

    def expert_tokens(
        self,
        batch: int,
        dtype: torch.dtype,
        state: torch.Tensor | None = None,
        has_state: torch.Tensor | None = None,
        queries: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The expert's input (B, [1 +] Q, D): the state token (when the model has one) and the queries
        (``queries`` (B, Q, D) replaces the learnable ones)."""
        hq = self.queries[None].expand(batch, -1, -1) if queries is None else queries
        hq = hq.to(dtype)
        if self.state_encoder is None:
            if state is not None:
                raise ValueError(
                    "a robot state was given but this model has no state token (state_dim=0); build it with "
                    "model_overrides.state_dim=<robot state width>, or leave the state out."
                )
            return hq
        return torch.cat([self.state_encoder(state, has_state, batch, dtype), hq], 1)

    def forward(
        self,
        input_ids: torch.Tensor,
        layout: TokenLayout,
        pixel_values: torch.Tensor | None = None,
        with_logits: bool = True,
        state: torch.Tensor | None = None,
        has_state: torch.Tensor | None = None,
    ) -> FastOutput:
        """Fast path: ``input_ids`` (B, T) prefix, ``pixel_values`` (N, 3, S, S) -> expert outputs at the queries.

        ``state`` (B, S) is the raw robot state of each row for the state token (``has_state`` (B,) bool marks
        the rows that have one; the others get the null token). ``with_logits=False`` leaves ``logits`` None:
        a training loss that needs them only at the target positions applies ``lm_head`` there (the (B, Q, V)
        tensor is the largest of a small model's step).
        """
        self._check_length(input_ids.shape[1] + self.config.num_expert_tokens, "prompt + queries")
        with torch.set_grad_enabled(self._generalist_needs_grad()):
            h = self.embed(input_ids, pixel_values)
            cache = KVCache()
            self.generalist(h, layout, cache, need_output=False)
        B = input_ids.shape[0]
        hq = self.expert_tokens(B, h.dtype, state, has_state)
        hq = self.expert(hq, self.query_layout(layout), cache)
        hidden = self.expert_norm(hq[:, -self.config.num_queries :])
        return FastOutput(hidden=hidden, logits=self.lm_head(hidden) if with_logits else None)

    def joint_forward(
        self,
        input_ids: torch.Tensor,
        layout: TokenLayout,
        pixel_values: torch.Tensor | None = None,
        queries: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        has_state: torch.Tensor | None = None,
    ) -> tuple[FastOutput, torch.Tensor]:
        """Reference: one packed pass over [prefix ; queries] with per-token routing and the full mask.

        Returns the expert outputs at the queries and the generalist's final hidden states (B, T, D)
        at the prefix. ``queries`` (B, Q, D) replaces the learnable queries (for leakage tests).
        """
        B, T = input_ids.shape
        h = self.embed(input_ids, pixel_values)
        x = torch.cat([h, self.expert_tokens(B, h.dtype, state, has_state, queries)], 1)
        full = layout.cat(self.query_layout(layout))
        route = torch.zeros(full.shape, dtype=torch.bool, device=x.device)
        route[:, T:] = True  # expert tokens
        mask = self._mask(full, 0, x.shape[1])
        rope = self.rotary_emb(x, full.position_ids)
        r_heads = route[:, None, :, None]
        r_tok = route[..., None]
        for layer in self.layers:
            qg, kg, vg = layer.gen.qkv(x, rope)
            qe, ke, ve = layer.exp.qkv(x, rope)
            q = torch.where(r_heads, qe, qg)
            k = torch.where(r_heads, ke, kg)
            v = torch.where(r_heads, ve, vg)
            a = attend(q, k, v, mask)
            x = torch.where(r_tok, layer.exp.finish(x, a), layer.gen.finish(x, a))
        gen_hidden = self.norm(x[:, :T])
        hidden = self.expert_norm(x[:, -self.config.num_queries :])
        return FastOutput(hidden=hidden, logits=self.lm_head(hidden)), gen_hidden

    def generalist_logits(
        self, input_ids: torch.Tensor, layout: TokenLayout, pixel_values: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Generalist-only logits (B, T, V) over a prompt (no queries): the HF-parity path."""
        return self.lm_head(self.generalist_hidden(input_ids, layout, pixel_values))

    def generalist_hidden(
        self, input_ids: torch.Tensor, layout: TokenLayout, pixel_values: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The generalist's final-norm hidden states (B, T, D) over a prompt: ``lm_head`` of them is the logits."""
        self._check_length(input_ids.shape[1], "prompt")
        h = self.generalist(self.embed(input_ids, pixel_values), layout)
        return self.norm(h)

    def _check_length(self, n: int, what: str) -> None:
        limit = self.config.max_position_embeddings
        if n > limit:
            raise ValueError(
                f"{what} is {n} tokens, longer than the context of {limit} tokens (max_position_embeddings); "
                "shorten the prompt, use fewer or smaller images, or lower max_new_tokens."
            )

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
                raise ValueError(
                    f"prompt {i} has {n_ph} {IMAGE_PLACEHOLDER} placeholder(s) but {len(imgs)} image(s); give one "
                    "image per placeholder."
                )
            encoded.append(self.prompts.encode(conv))
            flat_images.extend(imgs)
        input_ids, layout = collate(encoded, self.prompts.pad_id)
        pixel_values = None
        if flat_images:
            if self.vision is None:
                raise ValueError("images were given but this model has no vision tower (vision=None).")
            pixel_values = self.vision.preprocess(flat_images)
        dev = self.embed_tokens.weight.device
        pv = None if pixel_values is None else pixel_values.to(dev)
        return input_ids.to(dev), layout.to(dev), pv

    @torch.no_grad()
    def fast_reason(
        self, task_prompt: str | list[str] | list[Message], images: Any = None, state: Any = None
    ) -> FastReasoning:
        """Fast reasoning: one forward; the domain expert's token-wise prediction at the queries.

        Args:
            task_prompt: a prompt, a batch of prompts, or a conversation (list of messages).
            images: one image, or a list (one entry per prompt, each an image or a list of images).
            state: the raw robot state for the state token (models with ``state_dim > 0``): (S,) for one
                prompt or (B, S), array or tensor. None gives the null token (no robot).
        """
        input_ids, layout, pixel_values = self.encode(task_prompt, images)
        if state is not None:
            state = torch.as_tensor(state, dtype=torch.float32, device=input_ids.device)
            state = state.reshape(1, -1) if state.ndim == 1 else state
        out = self.forward(input_ids, layout, pixel_values, state=state)
        # max().indices: the same token as argmax, 4x faster than argmax over a bf16 vocabulary on CPU
        ids = out.logits.max(-1).indices
        is_eos = torch.zeros_like(ids, dtype=torch.bool)
        for e in self.prompts.eos_ids:
            is_eos |= ids == e
        # valid up to and including the first EOS
        before = is_eos.long().cumsum(1) - is_eos.long()
        mask = before == 0
        texts = []
        for b in range(ids.shape[0]):
            row = ids[b][mask[b] & ~is_eos[b]].tolist()
            texts.append(self.tokenizer.decode(row, skip_special_tokens=True))
        return FastReasoning(text=texts, token_ids=ids, hidden=out.hidden, mask=mask)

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
    ) -> SlowReasoning:
        """Slow reasoning: generalist-only autoregressive generation with a KV cache (dialogue mode).

        A conversation (list of messages with earlier assistant turns) gives multi-turn dialogue.
        """
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {max_new_tokens}.")
        input_ids, layout, pixel_values = self.encode(prompt, images)
        self._check_length(input_ids.shape[1] + max_new_tokens, "prompt + max_new_tokens")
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

    def _own_state(self) -> dict[str, torch.Tensor]:
        sd = self.state_dict()
        if self.config.tie_word_embeddings:
            sd.pop("lm_head.weight", None)
        return sd

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Writes ``config.json``, ``model.safetensors`` and the tokenizer files to ``path`` (atomically per file)."""
        from safetensors.torch import save_file

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        cfg = {"model_type": "motvla", "format_version": FORMAT_VERSION, **self.config.to_dict()}
        tmp = path / "config.json.tmp"
        tmp.write_text(json.dumps(cfg, indent=2))
        state = {k: v.detach().contiguous().cpu() for k, v in self._own_state().items()}
        tmp_w = path / "model.safetensors.tmp"
        save_file(state, str(tmp_w), metadata={"format": "pt", "motvla_format_version": str(FORMAT_VERSION)})
        self.tokenizer.save_pretrained(str(path))
        os.replace(tmp_w, path / "model.safetensors")
        os.replace(tmp, path / "config.json")
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, **overrides: Any) -> MoTVLA:
        """Loads a directory written by :meth:`save_pretrained` (strict: every key must match)."""
        path = Path(path)
        cfg = W.read_json(path / "config.json", "not a motvla directory (save_pretrained writes config.json)")
        if cfg.get("model_type") != "motvla":
            hint = (
                " It looks like a Qwen2 checkpoint: use MoTVLA.from_generalist."
                if cfg.get("model_type") == "qwen2"
                else ""
            )
            raise W.CheckpointError(
                f"{path}/config.json has model_type={cfg.get('model_type')!r}, expected 'motvla'.{hint}"
            )
        version = cfg.pop("format_version", None)
        cfg.pop("model_type")
        if version != FORMAT_VERSION:
            raise W.CheckpointError(
                f"{path} has format_version={version}; this motvla reads {FORMAT_VERSION}."
            )
        config = MoTVLAConfig.from_dict(cfg).replace(**overrides)
        model = cls(config, tokenizer=load_tokenizer(path))
        sd = W.load_safetensors_dir(path)
        own = model._own_state()
        W.check_keys(sd, own, what=f"checkpoint {path}")
        model.load_state_dict(sd, strict=not config.tie_word_embeddings)
        return model

    @classmethod
    def from_generalist(
        cls,
        hf_dir: str | os.PathLike,
        vision_dir: str | os.PathLike | None = None,
        tokenizer_dir: str | os.PathLike | None = None,
        **overrides: Any,
    ) -> MoTVLA:
        """Builds the backbone from a local HF Qwen2/Qwen2.5 directory and mirrors the domain expert.

        Args:
            hf_dir: directory with ``config.json`` (model_type ``qwen2``), safetensors weights (single or
                sharded) and the tokenizer files.
            vision_dir: optional local SigLIP directory (``SiglipVisionModel`` or ``SiglipModel``). Its
                connector into the LLM is randomly initialised: train it in stage 1.
            tokenizer_dir: where the tokenizer is, if not in ``hf_dir``.
            **overrides: MoTVLAConfig fields (e.g. ``num_queries=16``, ``expert_qk_norm=True``).
        """
        hf_dir = Path(hf_dir)
        if not hf_dir.is_dir():
            raise W.CheckpointError(
                f"{hf_dir} is not a directory; pass a local Qwen2/Qwen2.5 checkpoint directory."
            )
        hf = W.read_json(hf_dir / "config.json", "a Qwen2 checkpoint directory has a config.json")
        config = _config_from_qwen2(hf, hf_dir)
        vision = _vision_from_siglip(Path(vision_dir)) if vision_dir is not None else None
        tok_dir = Path(tokenizer_dir) if tokenizer_dir is not None else hf_dir
        if not any((tok_dir / f).is_file() for f in ("tokenizer.json", "vocab.json")):
            raise W.CheckpointError(
                f"no tokenizer files (tokenizer.json or vocab.json + merges.txt) in {tok_dir}; pass "
                "tokenizer_dir=<directory of the Qwen2 tokenizer>."
            )
        tokenizer = load_tokenizer(tok_dir)
        # The base's own chat template, when its tokenizer has one: the format it was tuned on.
        fmt = "chat_template" if getattr(tokenizer, "chat_template", None) else "chatml"
        config = config.replace(vision=vision, prompt_format=fmt).replace(**overrides)
        model = cls(config, tokenizer=tokenizer)
        sd = W.apply_key_map(
            W.load_safetensors_dir(hf_dir), W.qwen2_rules(), what=f"Qwen2 checkpoint {hf_dir}"
        )
        if config.tie_word_embeddings:
            sd.pop("lm_head.weight", None)
        if vision_dir is not None:
            sd.update(_load_siglip_weights(Path(vision_dir)))
        _load_partial(model, sd, what=f"Qwen2 checkpoint {hf_dir}", own=("generalist", "vision"))
        model.mirror_expert()
        if vision_dir is not None:
            warnings.warn(
                "the vision connector is randomly initialised (a HF Qwen2 + SigLIP pair has none): add "
                "'connector' to the trainable parts of stage 1, or start from a BAGEL checkpoint.",
                stacklevel=2,
            )
        return model

    @classmethod
    def from_bagel(cls, bagel_dir: str | os.PathLike, **overrides: Any) -> MoTVLA:
        """Builds the backbone from a BAGEL checkpoint directory and mirrors the domain expert.

        Reads what BAGEL's own loaders read (``llm_config.json``, ``vit_config.json``, ``ema.safetensors`` or
        ``model.safetensors``, the Qwen2 tokenizer files) and builds what they build: the language model with
        QK-norm and an untied output head whatever the config file says; the SigLIP tower with one layer fewer
        than ``vit_config.json`` names (BAGEL drops the last one), its learned position table and the
        connector's fixed 2-D table indexed in BAGEL's NaViT grid; the linear patch embedding turned into
        SigLIP's convolution. The prompt format is BAGEL's (``prompt_format='bagel'``). Images must be
        square at ``vision.image_size`` (default 378: what BAGEL's own resize makes of the paper's 384 px).
        The VAE and image-generation weights are dropped (see :func:`motvla.model.weights.bagel_rules`).

        Args:
            bagel_dir: the checkpoint directory (e.g. BAGEL-7B-MoT).
            **overrides: MoTVLAConfig fields (``num_queries=16``, ``vision={"image_size": 224}``, ...).
        """
        d = Path(bagel_dir)
        if not d.is_dir():
            raise W.CheckpointError(f"{d} is not a directory; pass a local BAGEL checkpoint directory.")
        llm = W.read_json(d / "llm_config.json", "a BAGEL checkpoint directory has llm_config.json")
        config = _config_from_bagel(llm, d)
        vit = W.read_json(d / "vit_config.json", "a BAGEL checkpoint directory has vit_config.json")
        weights_file = "ema.safetensors" if (d / "ema.safetensors").is_file() else "model.safetensors"
        raw = W.load_safetensors_dir(d, weights_file)
        vision = _vision_from_bagel(vit, raw, d)
        config = config.replace(vision=vision, prompt_format="bagel").replace(**overrides)
        model = cls(config, tokenizer=load_tokenizer(d))
        sd = W.apply_key_map(
            raw, W.bagel_rules(), W.bagel_transforms(vision.patch_size), what=f"BAGEL checkpoint {d}"
        )
        if config.tie_word_embeddings:
            sd.pop("lm_head.weight", None)
        _load_partial(model, sd, what=f"BAGEL checkpoint {d}", own=("generalist", "vision", "connector"))
        model.mirror_expert()
        return model


# ---------------------------------------------------------------------- helpers

COMPONENTS = ("generalist", "expert", "queries", "vision", "connector", "state")
EXPERT_SIDE = frozenset({"expert", "queries", "state"})
"""Components on the expert's side of the MoT: a trainable one alone leaves the generalist's prefix without grad."""


def _component(name: str) -> str:
    """The component (:data:`COMPONENTS`) a parameter name belongs to."""
    if name == "queries":
        return "queries"
    if name.startswith("state_encoder."):
        return "state"
    if name.startswith("vision.encoder"):
        return "vision"
    if name.startswith("vision."):
        return "connector"
    if ".exp." in name or name.startswith("expert_norm"):
        return "expert"
    return "generalist"


def _pick(logits: torch.Tensor, do_sample: bool, temperature: float, top_p: float, generator) -> torch.Tensor:
    if not do_sample:
        return logits.max(-1).indices
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0 when sampling, got {temperature}.")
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
    raise ValueError(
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
        raise ValueError(
            f"{len(images)} image entries for {batch} prompts; give one entry (image or list) per prompt."
        )
    return [list(i) if isinstance(i, list | tuple) else ([] if i is None else [i]) for i in images]


def _config_from_qwen2(hf: dict, where: Path, allow_qk_norm: bool = False) -> MoTVLAConfig:
    mt = hf.get("model_type")
    if mt != "qwen2":
        raise W.CheckpointError(
            f"{where} is not a Qwen2/Qwen2.5 checkpoint: its config.json has model_type={mt!r} (expected 'qwen2')."
        )
    if hf.get("use_sliding_window"):
        raise W.CheckpointError(
            f"{where} enables sliding-window attention, which MoTVLA's global attention does not support; set "
            "use_sliding_window=false in its config.json (Qwen2.5 checkpoints ship with it off)."
        )
    rope = hf.get("rope_parameters") or hf.get("rope_scaling") or {}
    rope_type = rope.get("rope_type", rope.get("type", "default"))
    if rope_type not in ("default", None):
        raise W.CheckpointError(
            f"{where} uses RoPE scaling {rope_type!r}; only the default RoPE is supported."
        )
    # transformers' Qwen2Config default (and BAGEL's) when the file names none
    theta = rope.get("rope_theta", hf.get("rope_theta", 10000.0))
    qk = bool(hf.get("qk_norm", False))
    if qk and not allow_qk_norm:
        raise W.CheckpointError(
            f"{where} sets qk_norm, which HF Qwen2 has not; load BAGEL checkpoints with from_bagel."
        )
    keys = (
        "vocab_size",
        "hidden_size",
        "intermediate_size",
        "num_hidden_layers",
        "num_attention_heads",
        "num_key_value_heads",
        "max_position_embeddings",
        "rms_norm_eps",
        "hidden_act",
    )
    missing = [k for k in keys if k not in hf]
    if missing:
        raise W.CheckpointError(f"{where}: config.json lacks {missing}.")
    return MoTVLAConfig(
        **{k: hf[k] for k in keys},
        head_dim=hf.get("head_dim"),
        rope_theta=float(theta),
        tie_word_embeddings=bool(hf.get("tie_word_embeddings", False)),
        generalist_qk_norm=qk,
        vision=None,
    )


# BAGEL's Qwen2Config defaults (modeling/bagel/qwen2_navit.py), for the fields its llm_config.json may leave out.
_BAGEL_LLM_DEFAULTS = {
    "vocab_size": 151936,
    "max_position_embeddings": 32768,
    "rms_norm_eps": 1e-6,
    "hidden_act": "silu",
    "rope_theta": 10000.0,
}
_BAGEL_IMAGE_SIZE = 378
"""Default input resolution of a BAGEL base: the paper's 384 px as BAGEL's resize makes it (a multiple of 14)."""


def _config_from_bagel(llm: dict, where: Path) -> MoTVLAConfig:
    """MoTVLAConfig of BAGEL's language model, as its loaders configure it: QK-norm on and the embeddings untied
    whatever the file says (BAGEL's app and training script force both), BAGEL's defaults for missing fields."""
    for key, forced in (("qk_norm", True), ("tie_word_embeddings", False)):
        if key in llm and bool(llm[key]) != forced:
            warnings.warn(
                f"{where}/llm_config.json sets {key}={llm[key]}, which BAGEL's loaders override with {forced}; "
                f"loading with {key}={forced}, as BAGEL does.",
                stacklevel=3,
            )
    filled = {**_BAGEL_LLM_DEFAULTS, **llm, "qk_norm": True, "tie_word_embeddings": False}
    filled.setdefault("model_type", "qwen2")
    return _config_from_qwen2(filled, where, allow_qk_norm=True)


def _vision_from_bagel(vit: dict, raw: dict[str, torch.Tensor], where: Path) -> VisionConfig:
    """The vision tower BAGEL builds from ``vit_config.json``: one layer fewer (its loaders use
    ``num_hidden_layers - 1``, its training script ``+ 1 + vit_select_layer`` with -2), learned positions
    (``rope=False``) in the grid of its ``vit_pos_embed`` table."""
    base = _vision_config_from_dict(vit)
    if vit.get("rope"):
        raise W.CheckpointError(
            f"{where}/vit_config.json sets rope=true (2-D RoPE in the ViT), which BAGEL's released models and "
            "loaders do not use and motvla does not implement."
        )
    n_layers = base.num_hidden_layers - 1
    prefix = "vit_model.vision_model.encoder.layers."
    held = {int(k[len(prefix) :].split(".")[0]) for k in raw if k.startswith(prefix)}
    if held and max(held) + 1 != n_layers:
        raise W.CheckpointError(
            f"{where} holds {max(held) + 1} ViT layers, but BAGEL builds {n_layers} from vit_config.json "
            f"(num_hidden_layers={base.num_hidden_layers} minus the last, which BAGEL does not use); set "
            f"num_hidden_layers={max(held) + 2} in vit_config.json if this checkpoint was written that way."
        )
    table = raw.get("vit_pos_embed.pos_embed")
    if table is None:
        raise W.CheckpointError(
            f"{where} has no vit_pos_embed.pos_embed: not a BAGEL checkpoint with visual understanding."
        )
    grid = round(table.shape[0] ** 0.5)
    if grid * grid != table.shape[0]:
        raise W.CheckpointError(f"vit_pos_embed.pos_embed has {table.shape[0]} rows, not a square grid.")
    size = min(_BAGEL_IMAGE_SIZE // base.patch_size, grid) * base.patch_size
    return dataclasses.replace(base, num_hidden_layers=n_layers, pos_embed_grid=grid, image_size=size)


def _vision_config_from_dict(v: dict) -> VisionConfig:
    if v.get("model_type") == "siglip" and "vision_config" in v:
        v = v["vision_config"]
    mt = v.get("model_type", "siglip_vision_model")
    if mt not in ("siglip_vision_model", "siglip"):
        raise W.CheckpointError(f"vision config has model_type={mt!r}; expected a SigLIP vision model.")
    from transformers import SiglipVisionConfig

    base = SiglipVisionConfig()  # missing fields take transformers' (and BAGEL's) SigLIP defaults
    return VisionConfig(
        image_size=v.get("image_size", base.image_size),
        patch_size=v.get("patch_size", base.patch_size),
        hidden_size=v.get("hidden_size", base.hidden_size),
        intermediate_size=v.get("intermediate_size", base.intermediate_size),
        num_hidden_layers=v.get("num_hidden_layers", base.num_hidden_layers),
        num_attention_heads=v.get("num_attention_heads", base.num_attention_heads),
        layer_norm_eps=v.get("layer_norm_eps", base.layer_norm_eps),
        hidden_act=v.get("hidden_act", base.hidden_act),
    )


def _vision_from_siglip(d: Path) -> VisionConfig:
    if not d.is_dir():
        raise W.CheckpointError(f"{d} is not a directory; pass a local SigLIP checkpoint directory.")
    return _vision_config_from_dict(W.read_json(d / "config.json", "a SigLIP directory has a config.json"))


def _load_siglip_weights(d: Path) -> dict[str, torch.Tensor]:
    return W.apply_key_map(W.load_safetensors_dir(d), W.siglip_rules(), what=f"SigLIP checkpoint {d}")


def _load_partial(model: MoTVLA, sd: dict[str, torch.Tensor], what: str, own: tuple[str, ...]) -> None:
    """Loads ``sd`` into the parameter groups ``own``; every parameter of those groups must be filled."""
    groups = model.parameter_groups()
    needed = {n for g in own for n in groups[g]}
    state = model._own_state()
    needed_state = {k: v for k, v in state.items() if k in needed}
    W.check_keys(sd, needed_state, what=what)
    _, unexpected = model.load_state_dict(sd, strict=False)
    assert not unexpected, unexpected  # check_keys ran first
