"""The action expert's configuration, :class:`ActionExpertConfig`: every field typed and range-checked. Stage 2
records it, an exported ``policy.json`` holds it; :mod:`motvla.model.action_expert` builds the network from it."""

from __future__ import annotations

import math
import numbers
import types
import typing
from dataclasses import MISSING, asdict, dataclass, fields

import numpy as np

from motvla.core.errors import ConfigError
from motvla.model.config import overrides_class


@dataclass
class ActionExpertConfig:
    action_dim: int
    """D_a: action dimensions (e.g. 4 for pd_ee_delta_pos, 7 for pd_ee_delta_pose)."""
    state_dim: int
    """D_s: the state vector's width (robot state, plus object poses in the privileged variant)."""
    action_horizon: int = 16
    obs_horizon: int = 5
    hde_dim: int | None = None
    """D: width of h^DE (the backbone's hidden size); None = no fast-reasoning conditioning."""
    num_queries: int = 16
    hde_global: bool = False
    """Also feed h^DE (the mean of its tokens) into every block's adaLN modulation, beside the timestep, as
    diffusion policy feeds its global condition (FiLM); False = h^DE reaches the chunk through cross-attention
    only. The modulation is multiplicative, which is what choosing between objects by the words needs
    (benchmarks/hde_selection.py measures both)."""
    state_split: list[int] | None = None
    """Widths of consecutive parts of the state vector, each its own conditioning token per frame (its own MLP and
    a learned part embedding), e.g. ``[25, 29, 13, 13]`` for the choice task's robot state, robot-and-goal, red cube
    and blue cube: object tokens, which the action tokens can pick one of by attention as they pick an image region.
    None = the whole state vector is one token per frame (the cross-attention then reads both cubes through one
    linear map, and choosing one of them by the words must be learned inside the state MLP). Sums to ``state_dim``."""
    target_parts: list[int] | None = None
    """Indices into ``state_split`` of the candidate objects (parts of one width, laid out alike, e.g. ``[2, 3]`` for
    the red and the blue cube): the words pick one. A query from the pooled h^DE attends over the candidates (keys:
    each part's token and its part embedding), and the softmax-weighted mix of their raw state becomes one more
    token per frame, through one MLP shared by all candidates: the policy then reads its target in one place, as a
    one-object task's policy reads its one object (``benchmarks/steer_oracle.py --variant target_first`` is this
    with the choice given). The selection is soft and learned end to end from the denoising loss; it needs h^DE and
    ``state_split``. The candidates' own tokens are left out of the conditioning: with them in, the chunk reads both
    objects from them, the target token adds nothing at first and the choice gets no gradient (measured on
    ``benchmarks/hde_selection.py``'s synthetic choice: the weight on the named object stays at 0.50 for 1,000
    steps with them, and moves without them). None = no target token (the paper's state space)."""
    use_images: bool = True
    image_size: int = 64
    image_grid: int = 2
    """Each frame becomes image_grid x image_grid visual tokens (``image_encoder: grid``)."""
    image_encoder: str = "grid"
    """``grid``: four stride-2 convolutions average-pooled to an image_grid x image_grid token grid. ``keypoints``:
    diffusion policy's spatial softmax: three stride-2 convolutions, num_keypoints heat maps on the 1/8 grid, each
    map's expected (x, y); one token per frame, keeping where things are rather than averaging it away."""
    num_keypoints: int = 32
    aux_dim: int = 0
    """> 0: a head that predicts an aux_dim target (e.g. the privileged object poses, a training-time-only
    signal; stage 2's ``aux_weight``) from each frame's visual tokens: ``forward(..., return_aux=True)``."""
    width: int = 256
    depth: int = 6
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0

    @classmethod
    def from_dict(cls, d: dict) -> ActionExpertConfig:
        """The config of ``d`` (a checkpoint's or a ``policy.json``'s ``action_expert``), every value checked
        against its field's type first: a file's ``width: "32"`` is named here, not a ``TypeError`` inside a
        layer's constructor."""
        if not isinstance(d, dict):
            raise ConfigError(f"the action-expert options are a JSON {type(d).__name__}, not an object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown action-expert option(s) {unknown}; known: {sorted(known)}")
        hints = typing.get_type_hints(cls)
        required = [f.name for f in fields(cls) if f.default is MISSING and f.name not in d]
        if required:
            raise ConfigError(f"the action-expert options lack {required}")
        for k, v in d.items():
            if not _is_a(v, hints[k]):
                raise ConfigError(
                    f"action-expert option {k!r} is {v!r} ({type(v).__name__}); expected {_type_name(hints[k])}"
                )
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    def __post_init__(self) -> None:
        for k in _POSITIVE:
            v = getattr(self, k)
            if v is not None and v < 1:
                raise ConfigError(f"action-expert option {k} must be >= 1, got {v}")
        if self.aux_dim < 0:
            raise ConfigError(f"action-expert option aux_dim must be >= 0, got {self.aux_dim}")
        if not self.mlp_ratio > 0 or not 0 <= self.dropout < 1:
            raise ConfigError(
                f"action-expert options mlp_ratio must be > 0 and dropout in [0, 1), got {self.mlp_ratio} and "
                f"{self.dropout}"
            )
        if self.hde_global and self.hde_dim is None:
            raise ConfigError(
                "hde_global needs h^DE (hde_dim); a policy without reasoning has no h^DE to pool"
            )
        if self.state_split is not None and (
            sum(self.state_split) != self.state_dim or min(self.state_split, default=0) < 1
        ):
            raise ConfigError(
                f"state_split {self.state_split} must be positive widths summing to state_dim={self.state_dim} (the "
                "state_keys' widths together, e.g. 25 for the robot state plus the privileged state's)"
            )
        if self.target_parts is not None:
            parts = self.state_split or []
            if self.hde_dim is None or not parts:
                raise ConfigError(
                    "target_parts needs h^DE (hde_dim) to choose by and state_split to choose among"
                )
            if len(set(self.target_parts)) < 2 or not all(0 <= i < len(parts) for i in self.target_parts):
                raise ConfigError(
                    f"target_parts {self.target_parts} must name at least two distinct parts of state_split {parts}"
                )
            widths = {parts[i] for i in self.target_parts}
            if len(widths) != 1:
                raise ConfigError(
                    f"target_parts {self.target_parts} have widths {sorted(widths)} in state_split {parts}: the "
                    "candidates must be laid out alike (one width) for one MLP to read whichever is chosen"
                )
        if self.image_encoder not in ("grid", "keypoints"):
            raise ConfigError(f"image_encoder must be 'grid' or 'keypoints', got {self.image_encoder!r}")
        if self.aux_dim and not self.use_images:
            raise ConfigError("aux_dim predicts from the visual tokens: it needs use_images: true")
        if self.width % self.heads:
            raise ConfigError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.use_images and self.image_size % 16:
            raise ConfigError(
                f"image_size must be a multiple of 16 (four stride-2 convolutions), got {self.image_size}"
            )


_POSITIVE = ("action_dim", "state_dim", "action_horizon", "obs_horizon", "hde_dim", "num_queries", "image_size",
             "image_grid", "num_keypoints", "width", "depth", "heads")  # fmt: skip
"""The sizes that must be at least 1 (``hde_dim`` when set)."""


def _is_a(v: object, t: object) -> bool:
    """Whether ``v`` (from JSON or YAML) is of the annotated field type ``t``: an int is not a bool (nor a bool an
    int), a float may be given as an int, a list's items are checked."""
    if t is bool:
        return isinstance(v, bool | np.bool_)
    if t is int:
        return isinstance(v, numbers.Integral) and not isinstance(v, bool | np.bool_)
    if t is float:
        return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_) and math.isfinite(v)
    if t is str:
        return isinstance(v, str)
    if t is type(None):
        return v is None
    args = typing.get_args(t)
    if typing.get_origin(t) in (typing.Union, types.UnionType):
        return any(_is_a(v, a) for a in args)
    if typing.get_origin(t) is list:
        return isinstance(v, list) and all(_is_a(x, args[0]) for x in v)
    return True


def _type_name(t: object) -> str:
    return getattr(t, "__name__", None) or str(t)


ActionExpertOverrides = overrides_class(ActionExpertConfig, "ActionExpertOverrides")
"""Stage 2's ``expert`` option: the ActionExpertConfig fields to set (width, depth, heads, use_images, ...); the
dims, horizons and h^DE width come from the data and the backbone unless set here."""
# A checkpoint records an instance by its class's module: the one it had before this file was split from
# motvla.model.action_expert (which re-exports it), so that checkpoints of either version name one allowed type.
ActionExpertOverrides.__module__ = "motvla.model.action_expert"
