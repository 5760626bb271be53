"""Motion-planned ManiSkill demonstrations with per-frame motion-step labels.

One demonstration of seed ``s``:

1. **plan** in ``pd_joint_pos`` with ManiSkill's own motion-planning solution (no rendering). The
   planner's move / close-gripper / open-gripper calls are followed (dry runs skipped), so every
   environment step is known to belong to the i-th call, which :data:`motvla.sim.tasks.TASKS` maps to
   a motion step.
2. **convert and render**: replay the joint-position plan in the policy's end-effector delta control
   mode with ManiSkill's converter (``from_pd_joint_pos``), rendering the camera at every step. The
   converter may take more than one step per planned step; each converted step keeps the motion step
   of the planned step it follows, so the labels stay exact when the frame indices shift.

Only demonstrations that succeed in both stages are kept; the rest are counted with their reason.
"""

from __future__ import annotations

import contextlib
import importlib
from dataclasses import dataclass
from functools import partial

import numpy as np

from motvla.core.errors import ConfigError
from motvla.data.formats import Episode
from motvla.data.shards import Skip
from motvla.sim.env import make_env, require_maniskill
from motvla.sim.tasks import task

PLAN_MODE = "pd_joint_pos"
EVAL_SEED_START = 1_000_000
"""Evaluation seeds start here; demonstration seeds are below it (disjoint by construction)."""


@dataclass
class PlannedDemo:
    actions: np.ndarray
    """(T, D) joint-position actions of the plan."""
    calls: np.ndarray
    """(T,) index of the planner call that issued each action."""
    n_calls: int
    success: bool


class _Calls:
    """Follows the planner's calls while active: ``current`` is the index of the call now running."""

    METHODS = (
        "move_to_pose_with_screw",
        "move_to_pose_with_RRTConnect",
        "move_to_pose_with_RRTStar",
        "open_gripper",
        "close_gripper",
    )

    def __init__(self) -> None:
        self.current = -1

    @contextlib.contextmanager
    def follow(self):
        from mani_skill.examples.motionplanning.two_finger_gripper.motionplanner import (
            TwoFingerGripperMotionPlanningSolver as Solver,
        )

        originals = {m: getattr(Solver, m) for m in self.METHODS if hasattr(Solver, m)}

        def wrap(fn):
            def wrapper(solver, *args, **kwargs):
                if not kwargs.get("dry_run", False):
                    self.current += 1
                return fn(solver, *args, **kwargs)

            return wrapper

        # Wrapped on the class for the duration of one solve() only, and restored after: the planner
        # is constructed inside ManiSkill's solution, so there is no instance to wrap beforehand.
        for m, fn in originals.items():
            setattr(Solver, m, wrap(fn))
        try:
            yield self
        finally:
            for m, fn in originals.items():
                setattr(Solver, m, fn)


def _make_action_log(env, calls: _Calls):
    gym = require_maniskill()

    class ActionLog(gym.Wrapper):
        """Records every action the planner sends and the call it belongs to."""

        def reset(self, **kwargs):
            self.actions: list[np.ndarray] = []
            self.call_of_step: list[int] = []
            self.last_info: dict = {}
            return self.env.reset(**kwargs)

        def step(self, action):
            self.actions.append(np.asarray(action, np.float32).reshape(-1))
            self.call_of_step.append(calls.current)
            out = self.env.step(action)
            self.last_info = out[-1]
            return out

    return ActionLog(env)


def _make_counter(env):
    gym = require_maniskill()

    class Counter(gym.Wrapper):
        """Counts steps of the original (planned) trajectory during conversion."""

        def reset(self, **kwargs):
            self.n = 0
            return self.env.reset(**kwargs)

        def step(self, action):
            self.n += 1
            return self.env.step(action)

    return Counter(env)


def _make_frame_log(env, counter):
    gym = require_maniskill()

    class FrameLog(gym.Wrapper):
        """Records the observation before every converted step, the action, and the planned step it follows."""

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self.obs = obs
            self.frames: list[tuple] = []
            self.last_info = info
            self.success_once = False
            return obs, info

        def step(self, action):
            self.frames.append(
                (_frame(self.env, self.obs), np.asarray(action, np.float32).reshape(-1), counter.n - 1)
            )
            obs, r, term, trunc, info = self.env.step(action)
            self.obs = obs
            self.last_info = info
            self.success_once |= bool(_item(info.get("success", False)))
            return obs, r, term, trunc, info

    return FrameLog(env)


def _item(x):
    return x.item() if hasattr(x, "item") else x


def _frame(env, obs) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, robot state (25,), privileged state (D,), image-mode extra (D_e,)) of one observation."""
    rgb = next(iter(obs["sensor_data"].values()))["rgb"][0].cpu().numpy().astype(np.uint8)
    priv = obs["state"][0].cpu().numpy().astype(np.float32)
    return rgb, robot_state(env), priv, image_obs_extra(env)[0]


def image_obs_extra(env) -> tuple[np.ndarray, dict[str, list]]:
    """What ManiSkill's image observation modes (``rgb``, ``rgbd``) give beside the camera frames and the robot's
    joints: the task's ``extra`` observation without its state-only entries (object poses), flattened, and its
    layout ``{"keys": [...], "dims": [...]}``. PickCube-v1's is ``is_grasped``, ``tcp_pose`` and ``goal_pos``: the
    goal marker is hidden from the cameras, so a visual policy knows the goal from here only."""
    u = env.unwrapped
    mode = u._obs_mode
    u._obs_mode = (
        "rgb"  # the env's own switch between its image-mode and state-mode extras ("state" in obs_mode)
    )
    try:
        extra = u._get_obs_extra(u.get_info())
    finally:
        u._obs_mode = mode
    parts = [
        np.asarray(v[0].cpu().numpy() if hasattr(v, "cpu") else v, np.float32).reshape(-1)
        for v in extra.values()
    ]
    layout = {"keys": list(extra), "dims": [len(p) for p in parts]}
    return (np.concatenate(parts) if parts else np.zeros(0, np.float32)), layout


def robot_state(env) -> np.ndarray:
    """(25,) float32 robot state as the demos record it (and the policy observes it): joint positions, joint
    velocities, end-effector pose."""
    u = env.unwrapped
    return np.concatenate(
        [
            u.agent.robot.get_qpos()[0].cpu().numpy(),
            u.agent.robot.get_qvel()[0].cpu().numpy(),
            u.agent.tcp.pose.raw_pose[0].cpu().numpy(),
        ]
    ).astype(np.float32)


def extra_layout(env_id: str, distractors: int = 0) -> dict[str, list]:
    """The layout of ``env_id``'s image-mode extra (:func:`image_obs_extra`), as the manifests record it."""
    env = make_env(env_id, obs_mode="state", distractors=distractors)
    try:
        env.reset(seed=0)
        return image_obs_extra(env)[1]
    finally:
        env.close()


_ENVS: dict = {}


def _env(key, factory):
    """Environments are built once per process and reused across seeds (building one costs seconds)."""
    if key not in _ENVS:
        _ENVS[key] = factory()
    return _ENVS[key]


def plan_demo(env_id: str, seed: int, distractors: int = 0) -> PlannedDemo:
    """Runs ManiSkill's motion-planning solution for ``env_id`` at ``seed``, following its calls."""
    spec = task(env_id)
    solve = importlib.import_module(spec.solution).solve
    calls = _Calls()
    env = _env(
        ("plan", env_id, distractors),
        lambda: make_env(env_id, obs_mode="none", control_mode=PLAN_MODE, distractors=distractors),
    )
    log = _make_action_log(env, calls)
    with calls.follow(), contextlib.redirect_stdout(None):
        try:
            res = solve(log, seed=seed, debug=False, vis=False)
        except Exception:  # the planner's own failures (screw-plan errors, IK) end the demo, not the run
            res = -1
    success = res != -1 and bool(_item(log.last_info.get("success", False)))
    return PlannedDemo(
        actions=np.stack(log.actions) if log.actions else np.zeros((0, 8), np.float32),
        calls=np.asarray(log.call_of_step, np.int64),
        n_calls=calls.current + 1,
        success=success,
    )


def demo_episode(
    index: int,
    *,
    env_id: str,
    seed_start: int,
    image_size: int,
    control_mode: str | None = None,
    distractors: int = 0,
    hold_steps: int = 0,
) -> Episode | Skip:
    """Demonstration ``index`` (seed ``seed_start + index``): planned, converted, rendered, labelled.

    ``control_mode`` defaults to the task's (:attr:`motvla.sim.tasks.TaskSpec.control_mode`); ``distractors``
    cubes are added to the scene (:mod:`motvla.sim.envs`). A language-steered task's episode names the target
    its seed drew in its motion steps and prompts. ``hold_steps`` frames of :func:`hold_action` are recorded
    after the planner's last action (labelled with the last motion step): the planner stops once the task is
    solved (for PickCube with the arm already still), so without them a policy never sees what to do once there, while
    an evaluation episode runs on and scores its last step (``success_at_end``; PickCube's success needs the
    robot still).
    """
    from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

    spec = task(env_id)
    control_mode = control_mode or spec.control_mode
    seed = seed_start + index
    if seed >= EVAL_SEED_START:
        raise ConfigError(f"demo seed {seed} reaches into the evaluation seeds (>= {EVAL_SEED_START}).")
    planned = plan_demo(env_id, seed, distractors)
    if not planned.success:
        return Skip("motion planner failed")
    if planned.n_calls != len(spec.call_steps):
        return Skip(f"planner made {planned.n_calls} calls, the decomposition expects {len(spec.call_steps)}")
    ori = _make_counter(
        _env(
            ("ori", env_id, distractors),
            lambda: make_env(env_id, obs_mode="none", control_mode=PLAN_MODE, distractors=distractors),
        )
    )
    tgt = _make_frame_log(
        _env(
            ("tgt", env_id, control_mode, image_size, distractors),
            lambda: make_env(
                env_id,
                obs_mode="rgb+state",
                control_mode=control_mode,
                image_size=image_size,
                distractors=distractors,
            ),
        ),
        ori,
    )
    ori.reset(seed=seed)
    tgt.reset(seed=seed)
    with contextlib.redirect_stdout(None):
        from_pd_joint_pos(control_mode, planned.actions, ori, tgt)
    if not tgt.success_once:
        return Skip(f"replay in {control_mode} did not succeed")
    if hold_steps:
        hold = hold_action(control_mode, tgt.frames[-1][1])
        for _ in range(hold_steps):
            tgt.step(hold)
    rgb, robot, priv, extra = (np.stack(x) for x in zip(*(f[0] for f in tgt.frames), strict=True))
    actions = np.stack([f[1] for f in tgt.frames])
    planned_step = np.asarray([f[2] for f in tgt.frames])
    step = np.asarray(spec.call_steps, np.int64)[planned.calls[planned_step]]
    if not all(np.isfinite(a).all() for a in (robot, actions, priv, extra)):
        # a simulator blow-up: filtered and counted (the manifest's "filtered"), never written (Episode refuses it)
        return Skip("non-finite state, privileged state or actions in the replay")
    step_texts, prompts = spec.texts(getattr(tgt.unwrapped, "target", None))
    return Episode(
        key=f"{env_id}-seed{seed:07d}",
        rgb=rgb,
        state=robot,
        actions=actions,
        step=step,
        step_texts=step_texts,
        task_prompts=prompts,
        env_id=env_id,
        control_mode=control_mode,
        seed=seed,
        success=True,
        privileged=priv,
        extra=extra,
    )


def hold_action(control_mode: str, last: np.ndarray) -> np.ndarray:
    """The action that keeps the arm where it is after ``last``: a delta controller's zero motion with the
    gripper as ``last`` left it (the gripper is the last dimension, an absolute command); an absolute
    controller's ``last`` again."""
    last = np.asarray(last, np.float32).reshape(-1)
    if "delta" not in control_mode:
        return last.copy()
    hold = np.zeros_like(last)
    hold[-1] = last[-1]
    return hold


def demo_maker(
    env_id: str,
    seed_start: int,
    image_size: int,
    control_mode: str | None = None,
    distractors: int = 0,
    hold_steps: int = 0,
):
    """A picklable ``make(i)`` for :func:`motvla.data.shards.write_shards` (worker processes)."""
    return partial(
        demo_episode,
        env_id=env_id,
        seed_start=seed_start,
        image_size=image_size,
        control_mode=control_mode,
        distractors=distractors,
        hold_steps=hold_steps,
    )
