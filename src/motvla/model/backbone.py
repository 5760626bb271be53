"""The MoTVLA reasoning backbone as a plain ``nn.Module``: generalist + mirrored domain expert sharing global
attention. No tokenizer and no file IO here: prompts become ids in :mod:`motvla.model.motvla` (the reasoning
API), weights come from :mod:`motvla.model.loading`.

Axis legend: ``B`` batch, ``T`` prefix tokens (formatted prompt with image tokens spliced in),
``Q`` learnable query tokens (``config.num_queries``), ``D`` model width, ``V`` vocabulary,
``N`` images, ``P`` image tokens per image.

Token layout of one sample: ``text | image | text | ... | [state] queries``. Text and image tokens are
routed to the generalist's weights, queries to the domain expert's (routing by segment, as in BAGEL's MoT
layer). With ``config.state_dim > 0`` a proprioceptive state token (:mod:`motvla.model.state`) opens the
queries' segment, on the expert's side too.
No generalist token attends to a query, so two implementations compute the same thing:

- the fast path (:meth:`MoTBackbone.forward`): the generalist runs over the prefix once, keeping each
  layer's keys/values (without autograd when the generalist is frozen), then the expert runs over the
  queries only, its layer ``i`` attending to [generalist K/V of layer i ; its own K/V]. Training and
  inference use this.
- the joint reference (:meth:`MoTBackbone.joint_forward`): one packed pass over [prefix ; queries] with
  per-token routing and the full segment mask. It is the test oracle.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch
from torch import nn
from transformers.models.qwen2.modeling_qwen2 import Qwen2RMSNorm, Qwen2RotaryEmbedding

from motvla.core.errors import CheckpointError, ConfigError
from motvla.model.config import MoTVLAConfig, compiles_attention
from motvla.model.layers import KV, MoTLayer, attend
from motvla.model.masks import TokenLayout, append_layout, block_mask, dense_mask, layout_key
from motvla.model.prompting import IMAGE_PLACEHOLDER
from motvla.model.state import StateEncoder
from motvla.model.vision import VisionTower

QWEN2_IMAGE_PAD_ID = 151655
"""``<|image_pad|>`` in every Qwen2/Qwen2.5 vocabulary: where the vision tower's tokens are written."""

COMPONENTS = ("generalist", "expert", "queries", "vision", "connector", "state")
EXPERT_SIDE = frozenset({"expert", "queries", "state"})
"""Components on the expert's side of the MoT: a trainable one alone leaves the generalist's prefix without grad."""


def component_of(name: str) -> str:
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


class FastOutput(NamedTuple):
    """Domain-expert outputs at the query positions.

    A named tuple, not a dataclass: DeepSpeed ZeRO-3 finds the tensors of a module's outputs only in tuples,
    lists and dicts, and without them it does not re-gather the module's own partitioned parameters (the
    queries) for the backward pass."""

    hidden: torch.Tensor
    """(B, Q, D) final hidden states of the expert (after its final norm): h^DE."""
    logits: torch.Tensor | None
    """(B, Q, V) token-wise predictions (None when not asked for)."""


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


class MoTBackbone(nn.Module):
    """Generalist (Qwen2-style) + mirrored domain expert + learnable queries + SigLIP vision tower.

    Args:
        config: the architecture.
        image_token_id: the token id whose embeddings :meth:`embed` replaces with image tokens
            (``<|image_pad|>``).
    """

    def __init__(self, config: MoTVLAConfig, image_token_id: int = QWEN2_IMAGE_PAD_ID) -> None:
        super().__init__()
        self.config = config
        self.image_token_id = image_token_id
        # recompute each trained layer's activations in backward instead of keeping them (a training setting,
        # not part of the model: the stages set it from their ``activation_checkpointing`` option)
        self.activation_checkpointing = False
        self._block_masks: dict = {}  # acting's and reasoning's block masks by layout (:meth:`_mask`)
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

    def init_tensor(self, name: str, seed: int) -> torch.Tensor:
        """A fresh value for the parameter ``name`` by :meth:`init_weights`'s rule for it, drawn from a generator of
        its own (seeded by ``seed`` and the name, on the CPU, whole): the same on every process and in any build
        order, so a model built into shards (:func:`motvla.model.loading.build`) gets the values a whole build
        gets. For the parameters weight files leave out (queries, the state token, a connector)."""
        import hashlib

        owner, _, attr = name.rpartition(".")
        module = self.get_submodule(owner) if owner else self
        param = module.get_parameter(attr)
        shape = tuple(
            getattr(param, "ds_shape", param.shape)
        )  # whole: a DTensor's, a ZeRO-3 parameter's ds_shape
        D = self.config.hidden_size
        gen = torch.Generator().manual_seed(
            int(hashlib.sha256(f"{seed}:{name}".encode()).hexdigest()[:15], 16)
        )
        if name.startswith("vision.encoder"):
            raise CheckpointError(
                f"{name} is SigLIP's (transformers' init), not initialised by name: load it from the vision weights."
            )
        if name in ("queries", "state_encoder.null") or (isinstance(module, nn.Linear) and attr == "weight"):
            std = D**-0.5 if module is self.lm_head else 0.02
            return torch.randn(shape, generator=gen) * std
        if isinstance(module, nn.Embedding):
            return torch.randn(shape, generator=gen) * D**-0.5
        if isinstance(module, nn.Linear) and attr == "bias":
            return torch.zeros(shape)
        if isinstance(module, Qwen2RMSNorm):
            return torch.ones(shape)
        raise ValueError(f"no initialisation rule for {name} ({type(module).__name__}.{attr})")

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
            groups[component_of(name)].append(name)
        return groups

    def _generalist_needs_grad(self) -> bool:
        if not torch.is_grad_enabled():
            return False
        return any(p.requires_grad for n, p in self.named_parameters() if component_of(n) not in EXPERT_SIDE)

    # ------------------------------------------------------------------ core computation

    def _mask(self, layout: TokenLayout, q_offset: int, rows: int):
        device = layout.segment.device.type
        backend = self.config.attn_backend
        if backend == "auto":
            backend = "flex" if device == "cuda" else "sdpa"
        # Single-token decode steps are cheaper with a dense row than with a block mask.
        if backend != "flex" or rows == 1:
            return dense_mask(layout, q_offset)
        compiled = compiles_attention(self.config, device)
        if torch.is_grad_enabled():  # training: every batch's layout is new
            return block_mask(layout, q_offset, compiled)
        # acting and reasoning meet the same layouts again (one prompt per episode): build each block mask once
        key = layout_key(layout, q_offset)
        cache = self._block_masks
        if key not in cache:
            if len(cache) >= 8:
                cache.pop(next(iter(cache)))
            cache[key] = block_mask(layout, q_offset, compiled)
        return cache[key]

    def embed(self, input_ids: torch.Tensor, pixel_values: torch.Tensor | None = None) -> torch.Tensor:
        """Token embeddings (B, T, D) with the vision tower's tokens written at the image-pad positions."""
        h = self.embed_tokens(input_ids)
        img = input_ids == self.image_token_id
        n_pad = int(img.sum())
        if n_pad == 0:
            if pixel_values is not None and len(pixel_values):
                raise ConfigError(
                    f"{len(pixel_values)} image(s) given but the prompt has no {IMAGE_PLACEHOLDER} placeholder."
                )
            return h
        if self.vision is None:
            raise ConfigError(
                "the prompt contains image tokens but this model has no vision tower (vision=None)."
            )
        P = self.config.vision.num_image_tokens
        n_img = 0 if pixel_values is None else pixel_values.shape[0]
        if n_pad != n_img * P:
            raise ConfigError(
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
        recompute = self.activation_checkpointing and torch.is_grad_enabled() and cache is None
        for i, layer in enumerate(self.layers):
            if recompute and (i < last or need_output):  # a generalist that trains (no cache: one pass)
                h = _checkpoint(_generalist_layer, layer.gen, h, rope, mask)
                continue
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
        recompute = self.activation_checkpointing and torch.is_grad_enabled()
        for i, layer in enumerate(self.layers):
            pk, pv = prefix.kv[i]
            if recompute:
                hq = _checkpoint(_expert_layer, layer.exp, hq, rope, pk, pv, mask)
            else:
                hq = _expert_layer(layer.exp, hq, rope, pk, pv, mask)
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
                raise ConfigError(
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
        self.check_length(input_ids.shape[1] + self.config.num_expert_tokens, "prompt + queries")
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
        self.check_length(input_ids.shape[1], "prompt")
        h = self.generalist(self.embed(input_ids, pixel_values), layout)
        return self.norm(h)

    def check_length(self, n: int, what: str) -> None:
        limit = self.config.max_position_embeddings
        if n > limit:
            raise ConfigError(
                f"{what} is {n} tokens, longer than the context of {limit} tokens (max_position_embeddings); "
                "shorten the prompt, use fewer or smaller images, or lower max_new_tokens."
            )

    # ------------------------------------------------------------------ user-facing reasoning

    def state_to_save(self) -> dict[str, torch.Tensor]:
        """The state dict without the tied head (it is the embedding)."""
        sd = self.state_dict()
        if self.config.tie_word_embeddings:
            sd.pop("lm_head.weight", None)
        return sd


def _expert_layer(half, hq, rope, pk, pv, mask):
    """One expert half over the queries, attending to the prefix's K/V (``pk``, ``pv``) and its own."""
    q, k, v = half.qkv(hq, rope)
    k = torch.cat([pk.to(k.dtype), k], 2)
    v = torch.cat([pv.to(v.dtype), v], 2)
    return half.finish(hq, attend(q, k, v, mask))


def _generalist_layer(half, h, rope, mask):
    q, k, v = half.qkv(h, rope)
    return half.finish(h, attend(q, k, v, mask))


def _checkpoint(fn, *args):
    """Activation checkpointing of one layer: its activations are recomputed in backward instead of kept
    (torch's non-reentrant checkpoint, which FSDP2 and DeepSpeed's ZeRO-3 hooks allow)."""
    from torch.utils.checkpoint import checkpoint

    return checkpoint(fn, *args, use_reentrant=False)
