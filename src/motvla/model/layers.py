"""One Mixture-of-Transformers layer: the generalist's decoder weights and the domain expert's mirror.

Axis legend: ``B`` batch, ``T`` tokens computed now, ``S`` all key/value tokens (cache + now),
``D`` model width, ``H`` query heads, ``G`` key/value heads (GQA), ``d`` head width.

Built from transformers' Qwen2 components (``Qwen2Attention`` for its projections, ``Qwen2MLP``,
``Qwen2RMSNorm``, ``apply_rotary_pos_emb``); the attention itself is computed here so that both experts'
queries, keys and values can be attended jointly (global attention) with one segment mask.
A :class:`MoTLayer` (generalist + expert pair) is the unit that FSDP / DeepSpeed ZeRO-3 shard.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Imported at module level on purpose: transformers 5 + DeepSpeed ZeRO-3 lose a kernels wrapper on
# modules built inside zero.Init when these classes are first imported there.
from transformers import Qwen2Config
from transformers.models.qwen2.modeling_qwen2 import (
    Qwen2Attention,
    Qwen2MLP,
    Qwen2RMSNorm,
    apply_rotary_pos_emb,
)

KV = tuple[torch.Tensor, torch.Tensor]


class ExpertLayer(nn.Module):
    """One expert's weights of one layer: attention projections, optional QK-norm, MLP, two norms.

    Parameter names follow transformers' ``Qwen2DecoderLayer`` (``self_attn.q_proj``, ``mlp.up_proj``,
    ``input_layernorm``, ...) plus ``q_norm`` / ``k_norm`` (per-head RMSNorm, BAGEL's QK-norm).
    """

    def __init__(self, config: Qwen2Config, layer_idx: int, qk_norm: bool) -> None:
        super().__init__()
        self.num_heads = config.num_attention_heads
        self.num_kv_heads = config.num_key_value_heads
        self.head_dim = config.head_dim
        self.self_attn = Qwen2Attention(config, layer_idx)
        if qk_norm:
            self.q_norm = Qwen2RMSNorm(self.head_dim, eps=config.rms_norm_eps)
            self.k_norm = Qwen2RMSNorm(self.head_dim, eps=config.rms_norm_eps)
        else:
            self.q_norm = nn.Identity()
            self.k_norm = nn.Identity()
        self.mlp = Qwen2MLP(config)
        self.input_layernorm = Qwen2RMSNorm(config.hidden_size, eps=config.rms_norm_eps)
        self.post_attention_layernorm = Qwen2RMSNorm(config.hidden_size, eps=config.rms_norm_eps)

    def qkv(
        self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x`` (B, T, D) -> q (B, H, T, d), k and v (B, G, T, d); q and k after QK-norm and RoPE."""
        B, T, _ = x.shape
        h = self.input_layernorm(x)
        attn = self.self_attn
        q = self.q_norm(attn.q_proj(h).view(B, T, self.num_heads, self.head_dim)).transpose(1, 2)
        k = self.k_norm(attn.k_proj(h).view(B, T, self.num_kv_heads, self.head_dim)).transpose(1, 2)
        v = attn.v_proj(h).view(B, T, self.num_kv_heads, self.head_dim).transpose(1, 2)
        cos, sin = rope
        q, k = apply_rotary_pos_emb(q, k, cos, sin)
        return q, k, v

    def finish(self, x: torch.Tensor, attn_out: torch.Tensor) -> torch.Tensor:
        """Residual stream after this layer: ``x`` (B, T, D), ``attn_out`` (B, T, H*d) -> (B, T, D)."""
        x = x + self.self_attn.o_proj(attn_out)
        return x + self.mlp(self.post_attention_layernorm(x))


class MoTLayer(nn.Module):
    """Generalist + domain-expert weights of one decoder layer (the sharding unit)."""

    def __init__(self, config: Qwen2Config, layer_idx: int, gen_qk_norm: bool, exp_qk_norm: bool) -> None:
        super().__init__()
        self.gen = ExpertLayer(config, layer_idx, gen_qk_norm)
        self.exp = ExpertLayer(config, layer_idx, exp_qk_norm)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask) -> torch.Tensor:
    """Attention of q (B, H, T, d) over k, v (B, G, S, d) -> (B, T, H*d).

    ``mask`` is a dense bool (B, 1, T, S) tensor (SDPA) or a :class:`~motvla.model.masks.FlexMask` (flex
    attention, compiled or eager).
    """
    if isinstance(mask, torch.Tensor):
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=True)
    else:
        out = _flex(q, k, v, block_mask=mask.block_mask, enable_gqa=True, compiled=mask.compiled)
    B, H, T, d = out.shape
    return out.transpose(1, 2).reshape(B, T, H * d)


_FLEX = None


def _flex(q: torch.Tensor, *args, compiled: bool = True, **kwargs):
    from torch.nn.attention.flex_attention import flex_attention

    if not compiled:
        return flex_attention(q, *args, **kwargs)  # eager: a forward-only reference off the GPU
    global _FLEX
    if _FLEX is None:
        # the fused kernel: one graph per shape (the data modules' length buckets keep the shapes few)
        _FLEX = torch.compile(flex_attention, dynamic=False)
    return _FLEX(q, *args, **kwargs)
