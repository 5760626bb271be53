"""Vision tower: transformers' ``SiglipVisionModel`` + a two-layer connector MLP into the LLM width.

Axis legend: ``N`` images, ``P`` patches (image tokens) per image, ``C`` vision width, ``D`` LLM width.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from transformers import SiglipVisionModel
from transformers.activations import ACT2FN

from motvla.core.errors import ConfigError, DataError
from motvla.model.config import VisionConfig

# SigLIP's preprocessing: pixel values in [0, 1] normalised with mean 0.5, std 0.5 -> [-1, 1].
_MEAN = 0.5
_STD = 0.5


class Connector(nn.Module):
    """``fc1`` (C -> D), activation, ``fc2`` (D -> D): BAGEL's MLP connector layout."""

    def __init__(self, in_dim: int, out_dim: int, act: str) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, out_dim)
        self.act = ACT2FN[act]
        self.fc2 = nn.Linear(out_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class VisionTower(nn.Module):
    """Images (N, 3, S, S) in SigLIP's normalisation -> image tokens (N, P, D)."""

    def __init__(self, config: VisionConfig, llm_width: int) -> None:
        super().__init__()
        self.config = config
        self.encoder = SiglipVisionModel(config.to_hf())
        self.connector = Connector(config.hidden_size, llm_width, config.connector_act)
        if config.pos_embed_grid > 0:
            # A fixed table in BAGEL; kept as a frozen parameter so checkpoints carry it.
            self.pos_embed = nn.Parameter(sincos_2d(config.pos_embed_grid, llm_width), requires_grad=False)
        else:
            self.pos_embed = None

    def position_ids(self, device: torch.device | None = None) -> torch.Tensor:
        """(P,) BAGEL's position id of every patch, row-major: ``row * pos_embed_grid + column`` (its
        ``get_flattened_position_ids_extrapolate``). Only for ``pos_embed_grid > 0``."""
        side = self.config.image_size // self.config.patch_size
        r = torch.arange(side, device=device)
        return (r[:, None] * self.config.pos_embed_grid + r[None, :]).reshape(-1)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        if self.pos_embed is None:
            feats = self.encoder(pixel_values=pixel_values).last_hidden_state
            return self.connector(feats)
        # BAGEL's layout: SigLIP's table is indexed by the patch's place in the largest grid, not by its
        # index in this image, so the embedding step is spelled out instead of SiglipVisionEmbeddings'.
        ids = self.position_ids(pixel_values.device)
        emb = self.encoder.embeddings
        x = emb.patch_embedding(pixel_values.to(emb.patch_embedding.weight.dtype)).flatten(2).transpose(1, 2)
        x = x + emb.position_embedding(ids)
        x = self.encoder.post_layernorm(self.encoder.encoder(inputs_embeds=x).last_hidden_state)
        tokens = self.connector(x)
        return tokens + self.pos_embed[ids].to(tokens.dtype)

    def preprocess(self, images: Sequence) -> torch.Tensor:
        """Images -> pixel values (N, 3, S, S); see :func:`preprocess_images`."""
        return preprocess_images(images, self.config.image_size)


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """(grid**2, dim) fixed 2-D sin-cos position table, row ``r * grid + c`` for patch (r, c): the first half of
    the channels encodes the column, the second the row, each as [sin | cos] over ``dim // 4`` frequencies
    ``10000 ** (-k / (dim // 4))`` (MAE's and DiT's table, which BAGEL's ``vit_pos_embed`` holds)."""
    if dim % 4:
        raise ConfigError(f"a 2-D sin-cos table needs a width divisible by 4, got {dim}.")
    quarter = dim // 4
    omega = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    idx = torch.arange(grid, dtype=torch.float64)
    row = idx.repeat_interleave(grid)  # r of row r * grid + c
    col = idx.repeat(grid)

    def one(pos: torch.Tensor) -> torch.Tensor:
        ang = pos[:, None] * omega[None]
        return torch.cat([ang.sin(), ang.cos()], 1)

    return torch.cat([one(col), one(row)], 1).float()


def preprocess_images(images: Sequence, size: int) -> torch.Tensor:
    """Images -> pixel values (N, 3, size, size) in SigLIP's normalisation.

    Accepts PIL images, uint8 arrays (H, W, 3), or float tensors (3, H, W) with values in [0, 1].
    Every image must already have the encoder's resolution; nothing is resized silently, because a
    silent resize changes what the model sees (aspect ratio, detail).
    """
    out = []
    for i, img in enumerate(images):
        t = _to_chw_float(img, i)
        if t.shape[1:] != (size, size):
            raise DataError(
                f"image {i} is {t.shape[2]}x{t.shape[1]} (WxH) but the vision encoder expects "
                f"{size}x{size}; resize or crop it to {size}x{size} first (e.g. "
                f"PIL.Image.resize(({size}, {size}))), or build the model with vision.image_size={t.shape[1]}."
            )
        out.append((t - _MEAN) / _STD)
    return torch.stack(out)


def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) uint8 with PIL's bicubic filter: the one resize of the data loaders and
    of the policy, so that a frame is resized the same way in training and in closed loop."""
    if img.shape[:2] == (size, size):
        return img
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((size, size), Image.BICUBIC))


def normalize_uint8(images: np.ndarray) -> np.ndarray:
    """uint8 images (..., H, W, 3) -> float32 pixel values (..., 3, H, W) in SigLIP's normalisation.

    The numpy twin of :func:`preprocess_images` for data loaders (no torch ops in the workers).
    """
    x = np.moveaxis(images, -1, -3).astype(np.float32)
    return x * np.float32(1 / (255.0 * _STD)) - np.float32(_MEAN / _STD)


def _to_chw_float(img, index: int) -> torch.Tensor:
    if isinstance(img, torch.Tensor):
        t = img
        if t.dtype == torch.uint8:
            t = t.float() / 255.0
        if t.ndim != 3 or t.shape[0] != 3:
            raise DataError(f"image {index}: a tensor image must be (3, H, W), got {tuple(t.shape)}.")
        return t.float()
    if hasattr(img, "convert"):  # PIL
        img = np.asarray(img.convert("RGB"))
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise DataError(f"image {index}: an array image must be (H, W, 3), got {arr.shape}.")
    if arr.dtype != np.uint8:
        raise DataError(f"image {index}: an array image must be uint8, got {arr.dtype}.")
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float() / 255.0
