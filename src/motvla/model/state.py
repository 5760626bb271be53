"""The proprioceptive state token of fast reasoning: robot state (B, S) -> one expert-side token (B, 1, D).

With ``MoTVLAConfig.state_dim > 0`` the domain expert decodes ``[state token ; queries]`` instead of the
queries alone: the state token sits in the queries' (full, bidirectional) segment, is routed to the
expert's weights and attends to the whole prefix, so the generalist never sees it (its slow reasoning is
unchanged) and the fast path keeps its no-grad prefix. π0.5 puts the robot state into its VLM prefix for
the same reason: a motion step ("Grasp it" vs "Lift it") is often plain in the joint positions and the
gripper opening, and hard to read from a small camera frame.

The state is scaled to [-1, 1] per dimension with the min / max of the training data (the episodes'
statistics, as stage 2 scales its states), with the same floor on the range; the statistics are
buffers, so they travel in every checkpoint of the model. Rows without a state (VQA samples of general
data, a prompt without a robot) get a learned ``null`` token instead.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn

from motvla.core.errors import CheckpointError, ConfigError, DataError
from motvla.model.vision import Connector

MIN_RANGE = 1e-2
"""Floor on a dimension's (max - min) before scaling (the state token's and ``motvla.data.stats.Normalizer``'s)."""
CLIP = 2.0
"""Scaled states are clipped to [-CLIP, CLIP]: a state far outside the training data stays finite."""


def check_finite_stats(
    stats: dict[str, list[float]], where: str, keys: tuple[str, ...] = ("min", "max")
) -> None:
    """Refuses statistics with NaN / inf in ``keys``: scaling by them turns every state or action into NaN
    (NaN loss, then NaN weights). ``where`` names them in the error, e.g. ``DIR/manifest.json stats.state``."""
    for k in keys:
        if k not in stats:
            raise DataError(
                f"{where} has no {k!r}; recompute the statistics (`motvla data stats EPISODE_DIR`)."
            )
        v = np.asarray(stats[k], dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise DataError(
                f"{where} {k} holds {bad.size} non-finite value(s) ({k}[{int(bad[0])}] = {v[bad[0]]}): the episodes "
                "it was computed from held NaN or inf. Regenerate those episodes, then recompute the statistics "
                "(`motvla data stats EPISODE_DIR`, which names the bad episode)."
            )


def minmax_scaling(
    lo: np.ndarray, hi: np.ndarray, min_range: float = MIN_RANGE
) -> tuple[np.ndarray, np.ndarray]:
    """(offset, range) that map per-dimension ``[lo, hi]`` onto [-1, 1] as ``(x - offset) / range * 2 - 1``; the
    range is floored at ``min_range`` and centred on the data, so a constant dimension maps to 0."""
    rng = np.maximum(hi - lo, min_range)
    centre = (hi + lo) / 2
    return centre - rng / 2, rng


class StateEncoder(nn.Module):
    """Robot state (B, S) -> the state token (B, 1, D): min-max scaled, then ``fc1``-act-``fc2`` (``mlp``)."""

    def __init__(self, state_dim: int, width: int, act: str = "gelu_pytorch_tanh") -> None:
        super().__init__()
        self.state_dim = state_dim
        self.mlp = Connector(state_dim, width, act)
        self.null = nn.Parameter(torch.zeros(width))
        self.register_buffer("lo", torch.full((state_dim,), -1.0))  # identity until set_stats
        self.register_buffer("scale", torch.full((state_dim,), 2.0))
        self.register_buffer("has_stats", torch.zeros((), dtype=torch.bool))
        self._warned = False

    @torch.no_grad()
    def set_stats(self, stats: dict[str, list[float]], where: str = "the state token's statistics") -> None:
        """Scaling from per-dimension ``min`` / ``max`` of the training data (an episode manifest's ``stats.state``);
        NaN or inf in them is refused (``where`` names them in the error)."""
        check_finite_stats(stats, where)
        lo = np.asarray(stats["min"], dtype=np.float64)
        hi = np.asarray(stats["max"], dtype=np.float64)
        if lo.shape != (self.state_dim,) or hi.shape != (self.state_dim,):
            raise ConfigError(
                f"state statistics have {lo.size} / {hi.size} dimensions (min / max) but the model's state "
                f"token reads state_dim={self.state_dim}; set model_overrides.state_dim to the robot state's width."
            )
        offset, rng = minmax_scaling(lo, hi)
        self.lo.copy_(torch.from_numpy(offset))
        self.scale.copy_(torch.from_numpy(rng))
        self.has_stats.fill_(True)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # a checkpoint carries the scaling as buffers: NaN there would make every state token NaN
        for name in ("lo", "scale"):
            t = state_dict.get(prefix + name)
            if isinstance(t, torch.Tensor) and not t.is_meta and not bool(torch.isfinite(t).all()):
                raise CheckpointError(
                    f"the state token's scaling {prefix}{name} in this checkpoint holds NaN or inf: it was trained "
                    "on statistics of non-finite data. Recompute the statistics (`motvla data stats EPISODE_DIR`) "
                    "and retrain stage 1, or use an earlier checkpoint."
                )
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def normalize(self, state: torch.Tensor) -> torch.Tensor:
        x = (state.float() - self.lo) / self.scale * 2 - 1
        return x.clamp(-CLIP, CLIP)

    def forward(
        self, state: torch.Tensor | None, has_state: torch.Tensor | None, batch: int, dtype: torch.dtype
    ) -> torch.Tensor:
        """``state`` (B, S) raw robot state (any float dtype) or None; ``has_state`` (B,) bool, None = every
        row that ``state`` gives. Returns (B, 1, D) in ``dtype``."""
        null = self.null.to(dtype)[None, None].expand(batch, 1, -1)
        if state is None:
            if has_state is not None and bool(has_state.any()):
                raise DataError("has_state marks rows with a robot state but no state was given.")
            return null
        if state.ndim != 2 or state.shape[0] != batch or state.shape[1] != self.state_dim:
            raise DataError(
                f"state must be (B={batch}, state_dim={self.state_dim}) robot states, got {tuple(state.shape)}; "
                "give the robot state vector as recorded in the demos (one row per prompt)."
            )
        if has_state is None:
            has_state = torch.ones(batch, dtype=torch.bool, device=state.device)
        if not bool(self.has_stats) and not self._warned:
            warnings.warn(
                "the state token has no scaling statistics (set_stats was never called), so the raw state is "
                "read unscaled; stage 1 sets them from the data, and its checkpoints carry them.",
                stacklevel=3,
            )
            self._warned = True
        ok = torch.isfinite(state).all(-1)
        if bool((has_state & ~ok).any()):
            raise DataError("the robot state holds NaN or inf values.")
        tok = self.mlp(self.normalize(torch.where(has_state[:, None], state, 0.0)).to(dtype))
        return torch.where(has_state[:, None, None], tok[:, None], null)
