"""Synthetic episodes several test modules write (the stage-2 tests' demo-like ones are in helpers/artifacts.py).

- :func:`stack_cube_episode` / :func:`write_stack_cube_episodes`: StackCube-like episodes of random frames whose
  action at frame t is t (the shard, loader and bad-data tests);
- :func:`small_episode`: a small PickCube-like episode whose arrays can be replaced (the non-finite, lock and
  small-input tests);
- :func:`privileged_state` / :func:`scene_episode`: privileged states in ManiSkill's layouts and episodes of them
  (the scene-description, stage-0 and ablation tests).
"""

import numpy as np

from motvla.data import Episode, compute_episode_stats, write_shards
from motvla.data.formats import EPISODE_FORMAT
from motvla.data.scenes import LAYOUTS
from motvla.sim.tasks import task

# ---------------------------------------------------------------------------------------------- StackCube-like


def stack_cube_episode(i, T=None, ds=7, da=4, hw=8, hde=False):
    """Episode ``i`` (seeded by it) of ``T`` frames (5-11 drawn if not given): random ``hw`` px frames, a random
    robot state of ``ds`` values, actions of ``da`` values equal to the frame index, 3 motion steps; with ``hde`` a
    random cached h^DE of 4 queries of 6 values."""
    rng = np.random.default_rng(i)
    T = T or int(rng.integers(5, 12))
    step = np.sort(rng.integers(0, 3, T))
    return Episode(
        key=f"ep-{i:04d}",
        rgb=rng.integers(0, 255, (T, hw, hw, 3), dtype=np.uint8),
        state=rng.normal(size=(T, ds)).astype(np.float32),
        actions=(np.arange(T)[:, None] + np.zeros((1, da))).astype(np.float32),  # action t == t
        step=step,
        step_texts=["Move toward the red cube.", "Pick up the red cube.", "Stack it on the green cube."],
        task_prompts=["Stack the red cube on the green cube.", "Put the red cube on top of the green one."],
        env_id="StackCube-v1",
        control_mode="pd_ee_delta_pos",
        seed=1000 + i,
        success=True,
        hde=rng.normal(size=(T, 4, 6)).astype(np.float16) if hde else None,
        hde_mask=np.ones((T, 4), bool) if hde else None,
    )


def write_stack_cube_episodes(path, n=6, **kw):
    """Episodes 0 .. n-1 of :func:`stack_cube_episode` (``kw`` passed on) as shards of 2 under ``path``, with their
    statistics; returns the manifest."""
    m = write_shards(
        path,
        lambda i: stack_cube_episode(i, **kw),
        n,
        fmt=EPISODE_FORMAT,
        prefix="ep",
        samples_per_shard=2,
        progress=False,
    )
    compute_episode_stats(path, progress=False)
    return m


# ---------------------------------------------------------------------------------------------- small PickCube-like


def small_episode(i: int, T: int = 8, **arrays: np.ndarray) -> Episode:
    """A small episode (robot state 5, privileged 6, actions 3); ``arrays`` replace its own."""
    rng = np.random.default_rng(i)
    kw = {
        "rgb": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8),
        "state": rng.normal(size=(T, 5)).astype(np.float32),
        "actions": rng.normal(size=(T, 3)).astype(np.float32),
        "privileged": rng.normal(size=(T, 6)).astype(np.float32),
        **arrays,
    }
    return Episode(
        key=f"ep-{i:04d}",
        step=np.zeros(T, np.int64),
        step_texts=["Move toward the red cube."],
        task_prompts=["Pick up the red cube."],
        env_id="PickCube-v1",
        control_mode="pd_ee_delta_pos",
        seed=i,
        success=True,
        **kw,
    )


# ---------------------------------------------------------------------------------------------- privileged scenes


def privileged_state(env_id, tcp, objects, gap=0.08, grasped=0.0):
    """A privileged state of ``env_id`` with the TCP and object positions given (identity orientations)."""
    lay = LAYOUTS[env_id]
    p = np.zeros(lay.width, np.float32)
    p[lay.qpos.start + 7 : lay.qpos.start + 9] = gap / 2
    p[lay.tcp_pose.start : lay.tcp_pose.start + 3] = tcp
    for name, xyz in objects.items():
        s = lay.objects[name]
        p[s.start : s.start + 3] = xyz
        p[s.start + 3] = 1.0
    if lay.is_grasped is not None:
        p[lay.is_grasped] = grasped
    return p


def scene_episode(env_id, seed, T=12):
    """An episode of ``env_id`` (its motion steps, prompts and control mode) of ``T`` frames seeded by ``seed``: random
    32 px frames, robot states and actions, and random privileged states (:func:`privileged_state`) of its layout."""
    rng = np.random.default_rng(seed)
    spec = task(env_id)
    names = list(LAYOUTS[env_id].objects)
    priv = np.stack(
        [
            privileged_state(
                env_id,
                rng.uniform(-0.1, 0.2, 3),
                {n: rng.uniform(-0.1, 0.1, 3) for n in names},
                gap=float(rng.uniform(0, 0.08)),
                grasped=float(rng.random() < 0.5),
            )
            for _ in range(T)
        ]
    )
    # the arm's joints and velocities span what the simulator gives (Panda joints within +-2.9 rad, velocities of a
    # few rad/s under a policy that is not trained), as real demos' statistics do: a policy trained on these and
    # rolled out in ManiSkill is not refused by the state-range check (motvla.inference.policy.STATE_MARGIN) for
    # a range the synthetic data never had. A separate generator: every other draw stays as it was.
    arm = np.random.default_rng(seed + 1_000_003)
    lay = LAYOUTS[env_id]
    priv[:, lay.qpos.start : lay.qpos.start + 7] = arm.uniform(-2.9, 2.9, (T, 7))
    priv[:, lay.qpos.stop : lay.qpos.stop + 9] = arm.uniform(-np.pi, np.pi, (T, 9))
    return Episode(
        key=f"{env_id}-seed{seed:07d}",
        rgb=rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8),
        state=rng.normal(size=(T, 25)).astype(np.float32),
        actions=rng.normal(size=(T, 4)).astype(np.float32),
        step=np.sort(rng.integers(0, len(spec.steps), T)),
        step_texts=list(spec.steps),
        task_prompts=list(spec.prompts),
        env_id=env_id,
        control_mode=spec.control_mode,
        seed=seed,
        success=True,
        privileged=priv,
    )
