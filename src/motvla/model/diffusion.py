"""Noise schedules and the denoising loop of the action expert (diffusers' DDPM / DDIM schedulers).

Training uses :class:`diffusers.DDPMScheduler` (epsilon prediction, 100 steps, ``squaredcos_cap_v2``
by default, as diffusion_policy and the paper); sampling uses DDPM or DDIM built from the same
configuration, with a configurable number of steps.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from motvla.core.errors import ConfigError

Sampler = Literal["ddpm", "ddim"]


def scheduler_config(
    num_train_timesteps: int = 100,
    beta_schedule: str = "squaredcos_cap_v2",
    prediction_type: str = "epsilon",
    clip_sample: bool = True,
) -> dict[str, Any]:
    if prediction_type not in ("epsilon", "sample"):
        raise ConfigError(f"prediction_type must be 'epsilon' or 'sample', got {prediction_type!r}")
    return {
        "num_train_timesteps": int(num_train_timesteps),
        "beta_schedule": beta_schedule,
        "prediction_type": prediction_type,
        "clip_sample": bool(clip_sample),
    }


def train_scheduler(config: dict[str, Any]) -> DDPMScheduler:
    return DDPMScheduler(**config)


def sample_scheduler(
    config: dict[str, Any], sampler: Sampler, num_steps: int
) -> DDPMScheduler | DDIMScheduler:
    if sampler not in ("ddpm", "ddim"):
        raise ConfigError(f"sampler must be 'ddpm' or 'ddim', got {sampler!r}")
    if not 1 <= num_steps <= config["num_train_timesteps"]:
        raise ConfigError(
            f"num_inference_steps must be in [1, {config['num_train_timesteps']}], got {num_steps}"
        )
    sched = DDPMScheduler(**config) if sampler == "ddpm" else DDIMScheduler(**config)
    sched.set_timesteps(num_steps)
    return sched


@torch.no_grad()
def denoise(
    expert,
    scheduler: DDPMScheduler | DDIMScheduler,
    cond: torch.Tensor,
    cond_mask: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Samples (B, H_A, D_a) normalised action chunks from pure noise, conditioned on ``cond``."""
    c = expert.config
    B = cond.shape[0]
    x = torch.randn(
        (B, c.action_horizon, c.action_dim), generator=generator, device=cond.device, dtype=torch.float32
    )
    for t in scheduler.timesteps:
        eps = expert(x, t.to(cond.device), cond, cond_mask).float()
        x = scheduler.step(eps, t, x, generator=generator).prev_sample
    return x


def action_weights(batch: dict, dtype: torch.dtype) -> torch.Tensor:
    """(B, H_A, D_a) weights of the action entries a loss counts: the window's real actions (``action_mask``) in
    its task's own dimensions (``action_dims``; a task narrower than the widest of a mixture is padded with zeros
    that count for nothing). A batch without ``action_dims`` counts every dimension."""
    mask = batch["action_mask"].to(dtype)[..., None]
    dims = batch.get("action_dims")
    if dims is None:
        return mask.expand(*mask.shape[:2], batch["actions"].shape[-1])
    return mask * dims.to(dtype)[:, None, :]
