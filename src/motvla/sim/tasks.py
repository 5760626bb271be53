"""The ManiSkill tasks of the paper, their motion decomposition and their prompt paraphrases.

Each motion-planning solution of ManiSkill issues a fixed sequence of planner calls (moves, gripper
closes and opens). ``call_steps`` maps the i-th call of a successful solution to the index of the motion
step it belongs to, in the paper's words; pick-up and move-to-destination are merged where the arm does
them in one motion, as the paper does.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

from motvla.core.errors import ConfigError


@dataclass(frozen=True)
class Camera:
    """The demo camera (ManiSkill's ``base_camera`` moved): where it is, what it looks at, its vertical
    field of view in radians. The demos are rendered with it and the policy sees it in closed loop."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float

    def sensor_config(self) -> dict:
        """The ``sensor_configs`` entry of ``gym.make`` for this camera (pose as [x, y, z, qw, qx, qy, qz])."""
        from mani_skill.utils import sapien_utils

        pose = sapien_utils.look_at(list(self.eye), list(self.target))
        raw = pose.raw_pose[0].tolist() if hasattr(pose, "raw_pose") else [*pose.p, *pose.q]
        return {"pose": [float(x) for x in raw], "fov": float(self.fov)}


TABLETOP_CAMERA = Camera(eye=(0.25, 0.0, 0.4), target=(-0.1, 0.0, 0.05), fov=1.2)
"""In front of the robot, close to the cube region and looking down at it. ManiSkill's default
``base_camera`` of PickCube / StackCube (eye (0.3, 0, 0.6), 90 degree field of view) shows the cube as
about 2 px of a 64 px frame, from which the motion step of a frame (the gripper around the cube, the cube
lifted) is hard to see: a CNN trained on the 32 px frames alone tells it 0.72 / 0.59 of the time on
held-out PickCube / StackCube demos from the default camera, 0.89 / 0.62 from this one
(``benchmarks/phase_probe.py``)."""


@dataclass(frozen=True)
class TaskSpec:
    env_id: str
    solution: str
    """Module of ManiSkill's motion-planning solution (its ``solve(env, seed)``)."""
    steps: tuple[str, ...]
    """Motion steps, in order."""
    call_steps: tuple[int, ...]
    """Motion-step index of each (non-dry-run) planner call of a full solution."""
    prompts: tuple[str, ...]
    """Task prompt paraphrases; the first is the canonical one, the others test steerability (Table 1 †)."""
    eval_steps: int
    """Episode length for closed-loop evaluation (the registered limit is shorter than the demos)."""
    control_mode: str = "pd_ee_delta_pos"
    """The policy's control mode. Position-only deltas learn best where the plan keeps the gripper's
    orientation (PickCube, StackCube); the peg and the tool are re-oriented on the way, which position
    deltas cannot follow (their replays fail), so those tasks use ``pd_ee_delta_pose``."""
    camera: Camera | None = None
    """The demo camera; ``None`` keeps the environment's own ``base_camera``."""
    targets: tuple[str, ...] = ()
    """A language-steered task's targets (``PickCubeChoice-v1``: the cube's colour); its ``steps`` and
    ``prompts`` are templates with ``{target}``, filled by :meth:`texts` with the episode's target."""
    target_state_split: tuple[int, ...] = ()
    """A steered task's stage-2 state (the privileged stage files' ``state_keys``: the robot state, then the
    privileged state) cut into consecutive parts, the last ``len(targets)`` of them the targets in ``targets`` order:
    how ``motvla table``'s MoTVLA column reads the named object through the target token (``expert.state_split`` and
    ``target_parts``). PickCubeChoice-v1: robot state 25, then the privileged state's robot-and-goal 29, red cube 13,
    blue cube 13 (each cube: pose 7, tcp-to-cube 3, cube-to-goal 3; a sim test checks them against the simulator)."""

    @property
    def target_parts(self) -> list[int]:
        """The indices of the targets' parts in :attr:`target_state_split` (empty for a task without targets)."""
        n = len(self.target_state_split)
        return list(range(n - len(self.targets), n)) if self.target_state_split else []

    @property
    def target_slots(self) -> dict[str, slice]:
        """Each target's columns in the privileged state (the parts of :attr:`target_state_split` after the robot
        state), e.g. PickCubeChoice-v1's red cube at 29:42 and blue cube at 42:55."""
        widths = self.target_state_split[1:]
        ends = list(itertools.accumulate(widths))
        return {
            t: slice(ends[i - 1] - widths[i - 1], ends[i - 1])
            for t, i in zip(self.targets, self.target_parts, strict=True)
        }

    def texts(self, target: str | None = None) -> tuple[list[str], list[str]]:
        """(motion steps, prompt paraphrases) of an episode; a steered task's name its ``target``."""
        if not self.targets:
            return list(self.steps), list(self.prompts)
        if target not in self.targets:
            raise ConfigError(f"{self.env_id} needs a target, one of {self.targets}; got {target!r}")
        return [s.format(target=target) for s in self.steps], [p.format(target=target) for p in self.prompts]


_SOL = "mani_skill.examples.motionplanning.panda.solutions."

_PICK_STEPS = (
    "Move toward the {target} cube.",
    "Grasp the {target} cube.",
    "Pick it up and move it to the green goal.",
)
_PICK_PROMPTS = (
    "Pick up the {target} cube and move it to the green goal.",
    "Lift the {target} cube to the green target.",
    "Grab the {target} block and bring it to the green marker.",
)
_PICK_CUBE = TaskSpec(
    env_id="PickCube-v1",
    solution=_SOL + "pick_cube",
    steps=tuple(s.format(target="red") for s in _PICK_STEPS),
    # reach, grasp | close | lift-and-move to the goal (one motion)
    call_steps=(0, 0, 1, 2),
    prompts=tuple(p.format(target="red") for p in _PICK_PROMPTS),
    eval_steps=150,
    camera=TABLETOP_CAMERA,
)
"""PickCube-v1 (its one red cube); PickCubeChoice-v1 is the same task with the cube named by the prompt."""

TASKS: dict[str, TaskSpec] = {
    t.env_id: t
    for t in (
        TaskSpec(
            env_id="StackCube-v1",
            solution=_SOL + "stack_cube",
            steps=(
                "Move toward the red cube.",
                "Pick up the red cube.",
                "Move it to the green cube.",
                "Stack the red cube on top of the green cube.",
            ),
            # reach, grasp | close, lift | align over the green cube | open
            call_steps=(0, 0, 1, 1, 2, 3),
            prompts=(
                "Stack the red cube on top of the green cube.",
                "Put the red cube on the green cube.",
                "Place the red block onto the green block.",
                "Pick up the red cube and stack it on the green one.",
            ),
            eval_steps=200,
            camera=TABLETOP_CAMERA,
        ),
        _PICK_CUBE,
        # motvla.sim.envs: a red and a blue cube, the prompt names the target; ManiSkill's pick_cube solution acts
        # on env.cube, which the environment points at the target
        replace(
            _PICK_CUBE,
            env_id="PickCubeChoice-v1",
            steps=_PICK_STEPS,
            prompts=_PICK_PROMPTS,
            targets=("red", "blue"),
            target_state_split=(25, 29, 13, 13),
        ),
        TaskSpec(
            env_id="PegInsertionSide-v1",
            solution=_SOL + "peg_insertion_side",
            steps=(
                "Move toward the peg.",
                "Grasp the peg.",
                "Align the peg with the hole.",
                "Insert the peg into the hole.",
            ),
            # reach, grasp | close | pre-insert + 3 refinements | insert
            call_steps=(0, 0, 1, 2, 2, 2, 2, 3),
            prompts=(
                "Insert the peg into the hole on the side of the box.",
                "Put the peg into the hole.",
                "Pick up the peg and push it into the side hole.",
            ),
            eval_steps=300,
            control_mode="pd_ee_delta_pose",
        ),
        TaskSpec(
            env_id="PullCubeTool-v1",
            solution=_SOL + "pull_cube_tool",
            steps=(
                "Move toward the L-shaped tool.",
                "Pick up the tool.",
                "Move the tool behind the red cube.",
                "Pull the red cube back with the tool.",
            ),
            # reach, grasp | close, lift | approach, hook | pull
            call_steps=(0, 0, 1, 1, 2, 2, 3),
            prompts=(
                "Use the L-shaped tool to pull the red cube closer.",
                "Grab the tool and pull the red cube toward the robot.",
                "Pull the red cube back with the hook-shaped tool.",
            ),
            eval_steps=300,
            control_mode="pd_ee_delta_pose",
        ),
    )
}


def task(env_id: str) -> TaskSpec:
    if env_id not in TASKS:
        raise ConfigError(f"no motion decomposition for {env_id!r}; supported tasks: {sorted(TASKS)}")
    return TASKS[env_id]
