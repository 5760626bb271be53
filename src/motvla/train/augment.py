"""Training-time augmentations of stage 2's batches."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(rgb: torch.Tensor, pad: int) -> torch.Tensor:
    """(B, H_I, H, W, 3) frames, each window shifted by up to ``pad`` pixels each way (one shift for all of a
    window's frames, so motion between them is kept), the border edge-padded: diffusion policy's random crop."""
    B, T, H, W, C = rgb.shape
    x = rgb.permute(0, 1, 4, 2, 3).reshape(B, T * C, H, W).float()
    x = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    off = torch.randint(0, 2 * pad + 1, (B, 2), device=rgb.device)
    # a slice per window: measured faster on CPU than one gather of all of them (29 vs 50 ms for 64 x 5 x 64 px)
    out = torch.stack([x[b, :, oy : oy + H, ox : ox + W] for b, (oy, ox) in enumerate(off.tolist())])
    return out.view(B, T, C, H, W).permute(0, 1, 3, 4, 2).to(rgb.dtype)
