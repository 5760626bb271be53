"""An independent reference for BAGEL: its on-disk layout and its forward pass, written from BAGEL's public
modeling code (``modeling/bagel/{bagel,qwen2_navit,siglip_navit,modeling_utils}.py``, ``data/data_utils.py``,
``app.py``) in plain torch, sharing nothing with motvla's loader or model.

What it reproduces (the understanding path and the MoT expert path, fp32):

- checkpoint: ``llm_config.json`` (no ``qk_norm`` key: BAGEL's config defaults it to true, its loaders force
  it; no ``rope_theta``: BAGEL's default 10000), ``vit_config.json`` (``num_hidden_layers`` one more than the
  tower BAGEL builds), ``ema.safetensors`` with BAGEL's key names: ``language_model.*`` with the ``*_moe_gen``
  generation expert, ``vit_model.vision_model.*`` with a *linear* patch embedding over (row, column, channel)
  patches, ``connector.*``, ``vit_pos_embed.pos_embed`` and the VAE path's modules. Every tensor is random
  and distinct, so a swapped or mis-reshaped tensor shows;
- the ViT (``patchify`` + linear patch embedding + learned positions at ``row * grid + col``, pre-LN layers,
  post-LN), the connector, ``vit_pos_embed`` at the same ids;
- the packed language model: per-split attention (``causal`` / ``full``, a later split sees earlier ones),
  one RoPE position for a whole image split, QK-norm before RoPE, GQA, routing to the ``*_moe_gen`` weights
  for generation tokens;
- ``Bagel.chat``: images first (one split each), then ``<|im_start|>{prompt}<|im_end|>``, then greedy decoding
  from ``<|im_start|>``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_file


@dataclass
class TinyBagel:
    vocab_size: int = 151936
    hidden: int = 64
    inter: int = 128
    layers: int = 2
    heads: int = 4
    kv_heads: int = 2
    eps: float = 1e-6
    theta: float = 10000.0  # BAGEL's Qwen2Config default (not written to llm_config.json)
    vit_hidden: int = 32
    vit_inter: int = 64
    vit_layers_in_config: int = 3  # BAGEL builds (and ema.safetensors holds) one fewer
    vit_heads: int = 2
    patch: int = 4
    grid: int = 8  # vit_max_num_patch_per_side
    vit_eps: float = 1e-6
    extra_llm_config: dict = field(default_factory=dict)

    @property
    def head_dim(self) -> int:
        return self.hidden // self.heads

    @property
    def vit_layers(self) -> int:
        return self.vit_layers_in_config - 1


def write_checkpoint(d: Path, c: TinyBagel, tokenizer, seed: int = 0) -> dict[str, torch.Tensor]:
    """Writes a BAGEL-layout directory and returns its state dict (BAGEL's key names)."""
    g = torch.Generator().manual_seed(seed)

    def w(*shape, scale=0.1):
        return torch.randn(*shape, generator=g) * scale

    def norm(n):
        return 0.5 + torch.rand(n, generator=g)

    sd: dict[str, torch.Tensor] = {}
    H, Fi, hd = c.hidden, c.inter, c.head_dim
    lm = "language_model.model."
    sd[lm + "embed_tokens.weight"] = w(c.vocab_size, H, scale=0.5)
    sd["language_model.lm_head.weight"] = w(c.vocab_size, H, scale=0.5)
    for suffix in ("", "_moe_gen"):
        sd[f"{lm}norm{suffix}.weight"] = norm(H)
        for i in range(c.layers):
            p = f"{lm}layers.{i}."
            for name, out_dim in (("q", c.heads * hd), ("k", c.kv_heads * hd), ("v", c.kv_heads * hd)):
                sd[f"{p}self_attn.{name}_proj{suffix}.weight"] = w(out_dim, H)
                sd[f"{p}self_attn.{name}_proj{suffix}.bias"] = w(out_dim)
            sd[f"{p}self_attn.o_proj{suffix}.weight"] = w(H, c.heads * hd)
            sd[f"{p}self_attn.q_norm{suffix}.weight"] = norm(hd)
            sd[f"{p}self_attn.k_norm{suffix}.weight"] = norm(hd)
            mlp = f"{p}mlp{suffix}."
            sd[mlp + "gate_proj.weight"] = w(Fi, H)
            sd[mlp + "up_proj.weight"] = w(Fi, H)
            sd[mlp + "down_proj.weight"] = w(H, Fi)
            sd[f"{p}input_layernorm{suffix}.weight"] = norm(H)
            sd[f"{p}post_attention_layernorm{suffix}.weight"] = norm(H)
    vm = "vit_model.vision_model."
    C, p = c.vit_hidden, c.patch
    sd[vm + "embeddings.patch_embedding.weight"] = w(C, p * p * 3, scale=0.2)  # BAGEL's Linear
    sd[vm + "embeddings.patch_embedding.bias"] = w(C)
    sd[vm + "embeddings.position_embedding.weight"] = w(c.grid**2, C, scale=0.5)
    for j in range(c.vit_layers):
        q = f"{vm}encoder.layers.{j}."
        for name in ("q", "k", "v", "out"):
            sd[f"{q}self_attn.{name}_proj.weight"] = w(C, C, scale=0.2)
            sd[f"{q}self_attn.{name}_proj.bias"] = w(C)
        for ln in ("layer_norm1", "layer_norm2"):
            sd[f"{q}{ln}.weight"] = norm(C)
            sd[f"{q}{ln}.bias"] = w(C)
        sd[q + "mlp.fc1.weight"] = w(c.vit_inter, C, scale=0.2)
        sd[q + "mlp.fc1.bias"] = w(c.vit_inter)
        sd[q + "mlp.fc2.weight"] = w(C, c.vit_inter, scale=0.2)
        sd[q + "mlp.fc2.bias"] = w(C)
    sd[vm + "post_layernorm.weight"] = norm(C)
    sd[vm + "post_layernorm.bias"] = w(C)
    sd["connector.fc1.weight"] = w(H, C, scale=0.2)
    sd["connector.fc1.bias"] = w(H)
    sd["connector.fc2.weight"] = w(H, H, scale=0.2)
    sd["connector.fc2.bias"] = w(H)
    sd["vit_pos_embed.pos_embed"] = w(c.grid**2, H, scale=0.5)  # random, not sin-cos: wrong ids show
    # The VAE-latent generation path (dropped by an understanding-only loader).
    sd["time_embedder.mlp.0.weight"] = w(H, 256)
    sd["time_embedder.mlp.0.bias"] = w(H)
    sd["time_embedder.mlp.2.weight"] = w(H, H)
    sd["time_embedder.mlp.2.bias"] = w(H)
    sd["vae2llm.weight"] = w(H, 4 * 16)
    sd["vae2llm.bias"] = w(H)
    sd["llm2vae.weight"] = w(4 * 16, H)
    sd["llm2vae.bias"] = w(4 * 16)
    sd["latent_pos_embed.pos_embed"] = w(16, H)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in sd.items()}, str(d / "ema.safetensors"))
    llm = {
        "architectures": ["Qwen2ForCausalLM"],
        "model_type": "qwen2",
        "vocab_size": c.vocab_size,
        "hidden_size": H,
        "intermediate_size": Fi,
        "num_hidden_layers": c.layers,
        "num_attention_heads": c.heads,
        "num_key_value_heads": c.kv_heads,
        "max_position_embeddings": 512,
        "rms_norm_eps": c.eps,
        "hidden_act": "silu",
        "tie_word_embeddings": False,
        "use_sliding_window": False,
        **c.extra_llm_config,
    }
    (d / "llm_config.json").write_text(json.dumps(llm))
    vit = {
        "model_type": "siglip_vision_model",
        "hidden_size": C,
        "intermediate_size": c.vit_inter,
        "num_hidden_layers": c.vit_layers_in_config,
        "num_attention_heads": c.vit_heads,
        "num_channels": 3,
        "image_size": c.grid * p,
        "patch_size": p,
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": c.vit_eps,
    }
    (d / "vit_config.json").write_text(json.dumps(vit))
    tokenizer.save_pretrained(str(d))
    return sd


# ---------------------------------------------------------------------- the ViT and the connector


def patchify(image: torch.Tensor, p: int) -> torch.Tensor:
    """(3, H, W) -> (H/p * W/p, p * p * 3), rows row-major over patches, features (row, column, channel)."""
    c, h, w = image.shape
    x = image.reshape(c, h // p, p, w // p, p)
    return torch.einsum("chpwq->hwpqc", x).reshape(-1, p * p * c)


def vit_position_ids(h: int, w: int, p: int, grid: int) -> torch.Tensor:
    """BAGEL's extrapolated ids: patch (r, c) -> r * grid + c."""
    return (torch.arange(h // p)[:, None] * grid + torch.arange(w // p)[None, :]).flatten()


def image_tokens(sd: dict[str, torch.Tensor], c: TinyBagel, image: torch.Tensor) -> torch.Tensor:
    """(3, H, W) normalised to [-1, 1] -> the image's LLM-width tokens (P, D), as ``forward_cache_update_vit``."""
    vm = "vit_model.vision_model."
    ids = vit_position_ids(image.shape[1], image.shape[2], c.patch, c.grid)
    x = patchify(image, c.patch) @ sd[vm + "embeddings.patch_embedding.weight"].T
    x = x + sd[vm + "embeddings.patch_embedding.bias"] + sd[vm + "embeddings.position_embedding.weight"][ids]
    C, nh = c.vit_hidden, c.vit_heads
    hd = C // nh
    for j in range(c.vit_layers):
        q = f"{vm}encoder.layers.{j}."

        def lin(t, name, q=q):
            return t @ sd[f"{q}{name}.weight"].T + sd[f"{q}{name}.bias"]

        r = x
        y = F.layer_norm(x, (C,), sd[q + "layer_norm1.weight"], sd[q + "layer_norm1.bias"], c.vit_eps)
        qs, ks, vs = (lin(y, f"self_attn.{n}_proj").view(-1, nh, hd).transpose(0, 1) for n in "qkv")
        att = torch.softmax(qs @ ks.transpose(1, 2) / math.sqrt(hd), -1) @ vs
        x = r + lin(att.transpose(0, 1).reshape(-1, C), "self_attn.out_proj")
        r = x
        y = F.layer_norm(x, (C,), sd[q + "layer_norm2.weight"], sd[q + "layer_norm2.bias"], c.vit_eps)
        x = r + lin(F.gelu(lin(y, "mlp.fc1"), approximate="tanh"), "mlp.fc2")
    x = F.layer_norm(x, (C,), sd[vm + "post_layernorm.weight"], sd[vm + "post_layernorm.bias"], c.vit_eps)
    x = F.gelu(x @ sd["connector.fc1.weight"].T + sd["connector.fc1.bias"], approximate="tanh")
    x = x @ sd["connector.fc2.weight"].T + sd["connector.fc2.bias"]
    return x + sd["vit_pos_embed.pos_embed"][ids]


# ---------------------------------------------------------------------- the packed language model


@dataclass
class Split:
    """One split of a packed BAGEL sequence."""

    embeds: torch.Tensor  # (n, D)
    positions: list[int]
    mode: str  # "causal" | "full"
    gen: bool = False  # routed to the *_moe_gen weights (generation tokens)


def attention_mask(splits: list[Split]) -> torch.Tensor:
    """BAGEL's ``prepare_attention_mask_per_sample`` as a bool (L, L) mask."""
    L = sum(len(s.positions) for s in splits)
    m = torch.zeros(L, L, dtype=torch.bool)
    start = 0
    for s in splits:
        n = len(s.positions)
        block = torch.ones(n, n, dtype=torch.bool)
        m[start : start + n, start : start + n] = block.tril() if s.mode == "causal" else block
        m[start : start + n, :start] = True
        start += n
    return m


def _rms(x: torch.Tensor, w: torch.Tensor, eps: float) -> torch.Tensor:
    x32 = x.float()
    return w * (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + eps))


def _rope(x: torch.Tensor, pos: torch.Tensor, theta: float) -> torch.Tensor:
    """x (L, h, d): Qwen2's rotate-half RoPE at positions ``pos`` (L,)."""
    d = x.shape[-1]
    inv = 1.0 / theta ** (torch.arange(0, d, 2, dtype=torch.float32) / d)
    ang = pos.float()[:, None] * inv[None]
    emb = torch.cat([ang, ang], -1)
    cos, sin = emb.cos()[:, None], emb.sin()[:, None]
    rot = torch.cat([-x[..., d // 2 :], x[..., : d // 2]], -1)
    return x * cos + rot * sin


def llm_hidden(sd: dict[str, torch.Tensor], c: TinyBagel, splits: list[Split]) -> torch.Tensor:
    """Final-norm hidden states (L, D) of a packed sequence (the MoT forward with und / gen routing)."""
    x = torch.cat([s.embeds for s in splits])
    pos = torch.tensor([p for s in splits for p in s.positions])
    gen = torch.tensor([s.gen for s in splits for _ in s.positions])[:, None]
    mask = attention_mask(splits)
    lm = "language_model.model."
    hd, nh, nkv = c.head_dim, c.heads, c.kv_heads

    def both(name: str, fn):
        """fn applied with the understanding weights and with the generation ones, chosen per token."""
        und = fn(name)
        if not bool(gen.any()):
            return und
        g = fn(name.replace("{s}", "_moe_gen"))
        return torch.where(gen if und.ndim == 2 else gen[..., None], g, und)

    for i in range(c.layers):
        p = f"{lm}layers.{i}."

        def W(name, p=p):
            return sd[p + name]

        r = x
        y = both("input_layernorm{s}.weight", lambda n, y=x: _rms(y, W(n.format(s="")), c.eps))
        q = both(
            "self_attn.q_proj{s}",
            lambda n, y=y: y @ W(n.format(s="") + ".weight").T + W(n.format(s="") + ".bias"),
        )
        k = both(
            "self_attn.k_proj{s}",
            lambda n, y=y: y @ W(n.format(s="") + ".weight").T + W(n.format(s="") + ".bias"),
        )
        v = both(
            "self_attn.v_proj{s}",
            lambda n, y=y: y @ W(n.format(s="") + ".weight").T + W(n.format(s="") + ".bias"),
        )
        q = q.view(-1, nh, hd)
        k = k.view(-1, nkv, hd)
        v = v.view(-1, nkv, hd)
        q = both("self_attn.q_norm{s}.weight", lambda n, t=q: _rms(t, W(n.format(s="")), c.eps))
        k = both("self_attn.k_norm{s}.weight", lambda n, t=k: _rms(t, W(n.format(s="")), c.eps))
        q, k = _rope(q, pos, c.theta), _rope(k, pos, c.theta)
        k = k.repeat_interleave(nh // nkv, 1)
        v = v.repeat_interleave(nh // nkv, 1)
        scores = torch.einsum("qhd,khd->hqk", q, k) / math.sqrt(hd)
        scores = scores.masked_fill(~mask[None], float("-inf"))
        att = torch.einsum("hqk,khd->qhd", torch.softmax(scores, -1), v).reshape(-1, nh * hd)
        x = r + both("self_attn.o_proj{s}.weight", lambda n, a=att: a @ W(n.format(s="")).T)
        r = x
        y = both("post_attention_layernorm{s}.weight", lambda n, y=x: _rms(y, W(n.format(s="")), c.eps))

        def mlp(n, y=y):
            m = n.format(s="")
            return (F.silu(y @ W(m + ".gate_proj.weight").T) * (y @ W(m + ".up_proj.weight").T)) @ W(
                m + ".down_proj.weight"
            ).T

        x = r + both("mlp{s}", mlp)
    return both("norm{s}.weight", lambda n: _rms(x, sd[lm + n.format(s="")], c.eps))


def embed(sd: dict[str, torch.Tensor], ids: list[int]) -> torch.Tensor:
    return sd["language_model.model.embed_tokens.weight"][torch.tensor(ids, dtype=torch.long)]


def logits(sd: dict[str, torch.Tensor], hidden: torch.Tensor) -> torch.Tensor:
    return hidden @ sd["language_model.lm_head.weight"].T


@dataclass
class ChatIds:
    bos: int  # <|im_start|>
    eos: int  # <|im_end|>
    start_of_image: int
    end_of_image: int

    @classmethod
    def of(cls, tokenizer) -> ChatIds:
        t = tokenizer.convert_tokens_to_ids
        return cls(t("<|im_start|>"), t("<|im_end|>"), t("<|vision_start|>"), t("<|vision_end|>"))


def chat_splits(
    sd: dict[str, torch.Tensor], c: TinyBagel, tokenizer, prompt: str, images: list[torch.Tensor]
) -> tuple[list[Split], list[int], int]:
    """The splits of ``Bagel.chat`` up to and including the start token; returns (splits, ids with image
    tokens as -1, the next RoPE position)."""
    t = ChatIds.of(tokenizer)
    splits: list[Split] = []
    ids: list[int] = []
    rope = 0
    for img in images:
        tok = image_tokens(sd, c, img)
        emb = torch.cat([embed(sd, [t.start_of_image]), tok, embed(sd, [t.end_of_image])])
        splits.append(Split(emb, [rope] * emb.shape[0], "full"))
        ids += [t.start_of_image, *[-1] * tok.shape[0], t.end_of_image]
        rope += 1
    text = [t.bos, *tokenizer.encode(prompt), t.eos]
    splits.append(Split(embed(sd, text), list(range(rope, rope + len(text))), "causal"))
    ids += text
    rope += len(text)
    splits.append(Split(embed(sd, [t.bos]), [rope], "causal"))  # generation starts from <|im_start|>
    ids.append(t.bos)
    return splits, ids, rope + 1


def greedy(sd, c: TinyBagel, splits: list[Split], next_pos: int, n: int) -> list[int]:
    """``generate_text`` greedy: each new token one causal position later (recomputed, no cache)."""
    out = []
    splits = list(splits)
    for _ in range(n):
        tok = int(logits(sd, llm_hidden(sd, c, splits))[-1].argmax())
        out.append(tok)
        splits.append(Split(embed(sd, [tok]), [next_pos], "causal"))
        next_pos += 1
    return out
