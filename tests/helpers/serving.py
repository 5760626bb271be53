"""Real policies around untrained action experts, and what the serving and rollout tests send them.

- :func:`served_policy` / :func:`served_observations` / :func:`openpi_client`: a 32 px policy, observations for it
  and openpi's own websocket client (tests/test_serve.py, tests/test_serve_hardening.py);
- :func:`untrained_pickcube_policy`: a 64 px policy with PickCube's dimensions that plays ManiSkill
  (tests/test_rollout.py, tests/test_serve.py).
"""

import numpy as np
import torch

from motvla.inference.policy import Policy
from motvla.model.action_expert import ActionExpert, ActionExpertConfig

# DDPM's schedule as stage 2 trains it (100 steps, squared cosine, epsilon prediction)
SCHED = {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "prediction_type": "epsilon",
         "clip_sample": True}  # fmt: skip


def uniform_stats(d, lo=-1.0, hi=1.0):
    """Normalisation statistics of ``d`` values that all range over [``lo``, ``hi``] (mean 0, std 1)."""
    return {"min": [lo] * d, "max": [hi] * d, "mean": [0.0] * d, "std": [1.0] * d}


def served_policy(backbone=None, **kw):
    """A real Policy around an untrained action expert (moved off its zero init, so that actions vary):
    32 px images, PickCube's state and actions, 2 denoising steps, chunks of 4 actions; with ``backbone`` (a
    MoTVLA) it reasons online on the task prompt "Pick up the red cube."."""
    torch.manual_seed(0)
    hde_dim = backbone.config.hidden_size if backbone is not None else None
    cfg = ActionExpertConfig(action_dim=4, state_dim=25, action_horizon=8, obs_horizon=2, use_images=True,
                             image_size=32, width=32, depth=1, heads=2, hde_dim=hde_dim)  # fmt: skip
    expert = ActionExpert(cfg)
    with torch.no_grad():
        for p in expert.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return Policy.build(expert, scheduler=SCHED,
                        normalization={"state": uniform_stats(25, -3, 3), "actions": uniform_stats(4)},
                        state_keys=["state"], hde="online" if backbone is not None else "none", backbone=backbone,
                        task_prompts=["Pick up the red cube."] if backbone is not None else None,
                        control_mode="pd_ee_delta_pos", env_id="PickCube-v1", image_size=32, num_inference_steps=2,
                        n_action_steps=4, **kw)  # fmt: skip


def served_observations(n, seed=0):
    """``n`` random observations for :func:`served_policy` (a robot state of 25, a 32 px frame), seeded by
    ``seed``."""
    rng = np.random.default_rng(seed)
    return [{"state": rng.normal(size=25).astype(np.float32), "rgb": rng.integers(0, 255, (32, 32, 3), np.uint8)}
            for _ in range(n)]  # fmt: skip


def openpi_client(url, **kw):
    """openpi-client's own ``WebsocketClientPolicy`` on the server at ``url`` (``kw`` passed on)."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    return WebsocketClientPolicy(host=url, **kw)


def untrained_pickcube_policy(use_images=True, **kw):
    """A real Policy around an untrained action expert with PickCube's dimensions (no backbone: hde none)."""
    torch.manual_seed(0)
    cfg = ActionExpertConfig(action_dim=4, state_dim=25, action_horizon=8, obs_horizon=2, use_images=use_images,
                             image_size=64, width=32, depth=1, heads=2)  # fmt: skip
    expert = ActionExpert(cfg)
    with torch.no_grad():
        for p in expert.parameters():
            p.add_(torch.randn_like(p) * 0.02)  # move off the zero init so actions vary
    return Policy.build(expert, scheduler={"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                                           "prediction_type": "epsilon", "clip_sample": True},
                        normalization={"state": uniform_stats(25, -3, 3), "actions": uniform_stats(4)},
                        state_keys=["state"], hde="none", control_mode="pd_ee_delta_pos", image_size=64,
                        num_inference_steps=2, n_action_steps=4, **kw)  # fmt: skip
