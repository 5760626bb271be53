"""Fast reasoning on camera frames in the robot VQA template: what stage 2, the feature cache and the policy share."""

from __future__ import annotations

import numpy as np
import torch

from motvla.core.errors import ConfigError, DataError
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
        raise DataError(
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


from motvla.inference.spec import CONDITIONING as CONDITIONINGS  # noqa: E402

"""What the action expert is conditioned on: the domain expert's hidden states at the queries (h^DE, the paper's
MoTVLA), or the generalist's alone (the paper's "Bagel w/ DP" baseline, which has no domain expert)."""


@torch.no_grad()
def generalist_features(backbone, frames, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """The generalist's final-norm hidden states at the last ``num_queries`` positions of the robot VQA prompt
    (the task words and the assistant turn's opening, where a causal generalist has read the frame and the task),
    (B, Q, D), and their mask (B, Q): the generalist-only baseline's conditioning, shaped as h^DE. No domain expert
    and no query runs."""
    size = backbone.config.vision.image_size
    ids, layout, pv = backbone.encode(
        [META_TEMPLATE.format(task=p) for p in prompts], images=resize_frames(frames, size)
    )
    q = backbone.config.num_queries
    if ids.shape[1] < q:
        raise ConfigError(
            f"the prompt is {ids.shape[1]} tokens, fewer than the {q} positions the features take"
        )
    hidden = backbone.generalist_hidden(ids, layout, pv)
    return hidden[:, -q:], layout.valid[:, -q:].to(hidden.device)


def conditioning_features(backbone, frames, prompts: list[str], states=None, source: str = "domain_expert"):
    """(features, mask) the action expert is conditioned on, from ``source`` (:data:`CONDITIONINGS`)."""
    if source == "generalist":
        return generalist_features(backbone, frames, prompts)
    if source != "domain_expert":
        raise ConfigError(f"the conditioning comes from one of {CONDITIONINGS}, got {source!r}")
    return hde_features(backbone, frames, prompts, states)
