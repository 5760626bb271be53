"""Making ManiSkill environments on CPU, with errors that say how to fix the machine."""

from __future__ import annotations

import os
from typing import Any

from motvla.core.errors import SimulatorError

INSTALL_HINT = "pip install -e '.[sim]' (mani-skill 3.0.1, sapien 3.0.3, mplib 0.1.1)"
RENDER_HINT = (
    "ManiSkill cannot render on this machine: SAPIEN found no usable Vulkan device. On CPU it needs a "
    "software Vulkan with descriptorBindingPartiallyBound (Mesa >= 23 lavapipe; Debian 12's Mesa 22 lacks "
    "it). Run `scripts/setup_sim_system.sh` (installs Mesa from bookworm-backports), then `motvla doctor`."
)


class SimulatorUnavailable(SimulatorError):
    """ManiSkill (or its renderer) cannot run here; the message says how to fix it."""


def require_maniskill():
    """Imports ManiSkill (registering its environments) or raises with the install command."""
    try:
        import gymnasium
        import mani_skill.envs  # noqa: F401  (registers the environments)
    except ImportError as e:
        raise SimulatorUnavailable(f"ManiSkill is not installed ({e}); {INSTALL_HINT}") from e
    from motvla.sim.envs import register_choice_env

    register_choice_env()  # motvla's own tasks (motvla.sim.envs)
    return gymnasium


def camera_of(env_id: str):
    """The demo camera of ``env_id`` (:attr:`motvla.sim.tasks.TaskSpec.camera`), or None for the env's own."""
    from motvla.sim.tasks import TASKS

    spec = TASKS.get(env_id)
    return spec.camera if spec is not None else None


def camera_record(env_id: str) -> dict | None:
    """The demo camera of ``env_id`` as manifests and checkpoints record it, in JSON form (lists, so it
    compares equal to a recorded one read back); None: the env's own."""
    cam = camera_of(env_id)
    return None if cam is None else {"eye": list(cam.eye), "target": list(cam.target), "fov": cam.fov}


def make_env(
    env_id: str,
    *,
    obs_mode: str = "state",
    control_mode: str = "pd_ee_delta_pos",
    image_size: int | None = None,
    max_episode_steps: int | None = None,
    distractors: int = 0,
    **kwargs: Any,
):
    """``gym.make`` on the CPU simulation and CPU renderer; rendering failures become ``SimulatorUnavailable``.

    With ``image_size``, the camera renders at that size from the task's demo camera (:func:`camera_of`),
    so demos and closed-loop rollouts see the same view. ``distractors``: that many distractor cubes added to
    the scene (:mod:`motvla.sim.envs`)."""
    gym = require_maniskill()
    from motvla.sim.envs import register_distractor_env

    registered_id = register_distractor_env(env_id, distractors)
    extra = dict(kwargs)
    if image_size is not None:
        extra["sensor_configs"] = {"width": image_size, "height": image_size}
        cam = camera_of(env_id)
        if cam is not None:
            extra["sensor_configs"]["base_camera"] = cam.sensor_config()
    if max_episode_steps is not None:
        extra["max_episode_steps"] = max_episode_steps
    try:
        return gym.make(
            registered_id,
            obs_mode=obs_mode,
            control_mode=control_mode,
            sim_backend="cpu",
            render_backend="cpu",
            **extra,
        )
    except gym.error.Error as e:
        raise SimulatorUnavailable(f"cannot make {env_id!r}: {e}") from e
    except RuntimeError as e:
        # SAPIEN reports a missing or unusable Vulkan driver as a bare RuntimeError from deep inside the
        # renderer ("vk::createInstanceUnique: ErrorIncompatibleDriver", "failed to find a rendering device").
        raise SimulatorUnavailable(f"{RENDER_HINT} (SAPIEN said: {e})") from e


def check_rendering(env_id: str = "PickCube-v1", image_size: int = 32) -> dict[str, Any]:
    """Makes an env with a camera, resets and steps it once; returns what it saw (raises if it cannot)."""
    import numpy as np

    env = make_env(env_id, obs_mode="rgb", image_size=image_size)
    try:
        try:
            obs, _ = env.reset(seed=0)
        except RuntimeError as e:
            raise SimulatorUnavailable(f"{RENDER_HINT} (SAPIEN said: {e})") from e
        rgb = next(iter(obs["sensor_data"].values()))["rgb"][0].cpu().numpy()
        if rgb.shape != (image_size, image_size, 3) or float(np.std(rgb)) == 0.0:
            raise SimulatorUnavailable(f"{RENDER_HINT} (the camera returned a blank {rgb.shape} image)")
        return {"env_id": env_id, "image_shape": rgb.shape, "vk_icd": os.environ.get("VK_ICD_FILENAMES")}
    finally:
        env.close()
