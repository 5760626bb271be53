"""Fast reasoning on camera frames in the robot VQA template: what stage 2, the feature cache and the policy share."""

from __future__ import annotations

import numpy as np
import torch

from motvla.model.prompting import META_TEMPLATE
from motvla.model.vision import resize_image


def resize_frames(frames: np.ndarray | torch.Tensor, size: int) -> list[np.ndarray]:
    """(B, H, W, 3) uint8 -> list of (size, size, 3) uint8, resized as the VQA loader does (PIL bicubic)."""
    arr = frames.cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    return [resize_image(f, size) for f in arr]


@torch.no_grad()
def reason_on_frames(backbone, frames, prompts: list[str], states=None):
    """Fast reasoning of ``backbone`` (a :class:`motvla.model.FastReasoning`) on frames (B, H, W, 3) uint8 with
    one task prompt each, in the robot VQA template, the frames resized as the VQA loader does.

    ``states`` (B, D_s): the raw robot state of each frame, read by a backbone with a state token (ignored
    by one without, as the paper's model takes none)."""
    size = backbone.config.vision.image_size
    if backbone.state_encoder is None:
        states = None
    elif states is None:
        raise ValueError(
            "this stage-1 backbone has a state token (state_dim="
            f"{backbone.config.state_dim}) but no robot states were given for fast reasoning (a policy "
            "observation needs its 'state')."
        )
    return backbone.fast_reason(
        [META_TEMPLATE.format(task=p) for p in prompts], images=resize_frames(frames, size), state=states
    )


def hde_features(backbone, frames, prompts: list[str], states=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(h^DE, mask) of :func:`reason_on_frames`: the conditioning of the action expert."""
    out = reason_on_frames(backbone, frames, prompts, states)
    return out.hidden, out.mask
