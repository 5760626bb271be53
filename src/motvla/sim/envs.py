"""motvla's own ManiSkill scenes: distractor objects (any task) and the two-cube language-steering task.

**Distractors** (the paper adds objects that are not the target to its scenes): ``make_env(env_id,
distractors=N)`` builds the task with N small cubes of colours no task object has, laid flat on the table
at least :data:`CLEARANCE` from every task object, from its goal and from each other. They are drawn from
the episode's generator *after* the task's own randomisation, so a seed lays out the task exactly as
without them, with the distractors added. They are not in the privileged state (they carry nothing the task
needs): only the camera sees them. The variant is a registered environment of its own
(:func:`distractor_env_id`); :func:`scene_record` is what manifests and checkpoints record.

**Language steering** (``PickCubeChoice-v1``): PickCube-v1 with a second cube of the same size, blue. The
prompt names the target (``red`` or ``blue``); success is the *named* cube at the goal with the robot still.
The target is drawn from the seed, or set by ``reset(options={"target": ...})`` so that one seed can be
played with each prompt. The privileged state holds both cubes in a fixed order and nothing of the target:
a policy learns which cube to move only from the words.
"""

from __future__ import annotations

from typing import Any

from motvla.core.errors import ConfigError

DISTRACTOR_COLOURS = {
    "blue": (0.1, 0.3, 1.0, 1.0),
    "yellow": (1.0, 0.85, 0.1, 1.0),
    "purple": (0.6, 0.2, 0.8, 1.0),
    "orange": (1.0, 0.5, 0.0, 1.0),
    "cyan": (0.0, 0.9, 0.9, 1.0),
}
"""Colours of the distractor cubes, in the order they are added (none is a task object's red or green)."""
DISTRACTOR_HALF_SIZE = 0.012
"""Half the side of a distractor cube (m): smaller than PickCube's 0.02 m cube, as the paper's small cubes."""
CLEARANCE = 0.06
"""Minimum xy distance (m) of a distractor from a task object, the goal and the other distractors: the
gripper (0.08 m open) passes a task object without touching one."""
DISTRACTOR_REGION = 0.2
"""Distractors lie in the square of this half-side (m) around the task's spawn centre."""
MAX_DISTRACTORS = len(DISTRACTOR_COLOURS)
CHOICE_ENV = "PickCubeChoice-v1"
CHOICE_CLEARANCE = 0.08
"""Minimum xy distance (m) of the two cubes' centres in ``PickCubeChoice-v1``: the open gripper (fingers up to
about 5 cm from its centre) closes on one cube without landing on the other (at 6 cm, a demo's grasp failed)."""
CHOICE_TARGETS = ("red", "blue")
_TABLE_ACTORS = {"ground", "table-workspace"}

_registered: dict[str, str] = {}


def distractor_env_id(env_id: str, n: int) -> str:
    """The registered id of ``env_id`` with ``n`` distractors (``env_id`` itself for 0)."""
    if n == 0:
        return env_id
    name, _, version = env_id.rpartition("-")
    return f"{name}-{n}Distractors-{version}"


def scene_record(distractors: int) -> dict[str, Any] | None:
    """The distractor setting as manifests and checkpoints record it (None: the task's own scene)."""
    if distractors == 0:
        return None
    return {
        "distractors": distractors,
        "colours": list(DISTRACTOR_COLOURS)[:distractors],
        "half_size": DISTRACTOR_HALF_SIZE,
        "clearance": CLEARANCE,
    }


def check_distractors(n: int) -> None:
    if not 0 <= n <= MAX_DISTRACTORS:
        raise ConfigError(f"distractors must be between 0 and {MAX_DISTRACTORS} (one per colour), got {n}")


def register_distractor_env(env_id: str, n: int) -> str:
    """Registers (once per process) ``env_id`` with ``n`` distractors and returns its id."""
    check_distractors(n)
    new_id = distractor_env_id(env_id, n)
    if n == 0 or new_id in _registered:
        return new_id
    import gymnasium as gym
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    if env_id not in REGISTERED_ENVS:
        raise ConfigError(f"cannot add distractors to {env_id!r}: not a registered ManiSkill environment")
    base = REGISTERED_ENVS[env_id].cls
    steps = gym.spec(env_id).max_episode_steps
    cls = type(
        base.__name__.replace("Env", "") + f"{n}DistractorsEnv",
        (_DistractorMixin, base),
        {"NUM_DISTRACTORS": n},
    )
    register_env(new_id, max_episode_steps=steps, override=True)(cls)
    _registered[new_id] = env_id
    return new_id


class _DistractorMixin:
    """Adds ``NUM_DISTRACTORS`` small cubes to a ManiSkill task (see the module docstring)."""

    NUM_DISTRACTORS = 0

    def _load_scene(self, options: dict):
        import sapien
        from mani_skill.utils.building import actors

        super()._load_scene(options)
        self.distractors = [
            actors.build_cube(
                self.scene,
                half_size=DISTRACTOR_HALF_SIZE,
                color=list(colour),
                name=f"distractor-{name}",
                initial_pose=sapien.Pose(p=[0.3 + 0.1 * i, 0.5, DISTRACTOR_HALF_SIZE]),
            )
            for i, (name, colour) in enumerate(list(DISTRACTOR_COLOURS.items())[: self.NUM_DISTRACTORS])
        ]

    def _initialize_episode(self, env_idx, options: dict):
        import torch
        from mani_skill.envs.utils import randomization
        from mani_skill.utils.structs.pose import Pose

        super()._initialize_episode(env_idx, options)  # the task's own layout first: unchanged by a seed
        with torch.device(self.device):
            b = len(env_idx)
            taken = [a.pose.p[env_idx, :2] for a in self._task_actors()]
            centre = torch.tensor(getattr(self, "cube_spawn_center", (0.0, 0.0)), dtype=torch.float32)
            for actor in self.distractors:
                xy = _place_in(b, centre, DISTRACTOR_REGION, taken, CLEARANCE)
                taken.append(xy)
                xyz = torch.cat([xy, torch.full((b, 1), DISTRACTOR_HALF_SIZE)], dim=1)
                qs = randomization.random_quaternions(b, lock_x=True, lock_y=True)
                actor.set_pose(Pose.create_from_pq(xyz, qs))

    def _task_actors(self):
        """Every actor of the task (objects, goal markers) other than the table, the ground and the distractors."""
        mine = {a.name for a in self.distractors}
        return [a for name, a in self.scene.actors.items() if name not in _TABLE_ACTORS and name not in mine]


def register_choice_env() -> str:
    """Registers ``PickCubeChoice-v1`` (once per process)."""
    if CHOICE_ENV in _registered:
        return CHOICE_ENV
    from mani_skill.envs.tasks import PickCubeEnv
    from mani_skill.utils.registration import register_env

    class PickCubeChoiceEnv(PickCubeEnv):
        """PickCube-v1 with a red and a blue cube; the prompt names the one to take to the goal."""

        def _load_scene(self, options: dict):
            import sapien
            from mani_skill.utils.building import actors

            super()._load_scene(options)  # the table, the red cube (self.cube) and the goal
            self.cubes = {"red": self.cube}
            self.cubes["blue"] = actors.build_cube(
                self.scene,
                half_size=self.cube_half_size,
                color=list(DISTRACTOR_COLOURS["blue"]),
                name="cube-blue",
                initial_pose=sapien.Pose(p=[0.3, 0.5, self.cube_half_size]),
            )
            self.target = "red"

        def _initialize_episode(self, env_idx, options: dict):
            import torch
            from mani_skill.envs.utils import randomization
            from mani_skill.utils.structs.pose import Pose

            self.cube = self.cubes["red"]
            super()._initialize_episode(
                env_idx, options
            )  # the red cube and the goal, as PickCube-v1 lays them
            with torch.device(self.device):
                b = len(env_idx)
                red = self.cubes["red"].pose.p[env_idx, :2]
                half = self.cube_spawn_half_size
                centre = torch.tensor(self.cube_spawn_center, dtype=torch.float32)
                xy = _place_in(b, centre, half, [red], CHOICE_CLEARANCE)
                xyz = torch.cat([xy, torch.full((b, 1), self.cube_half_size)], dim=1)
                qs = randomization.random_quaternions(b, lock_x=True, lock_y=True)
                self.cubes["blue"].set_pose(Pose.create_from_pq(xyz, qs))
                drawn = CHOICE_TARGETS[int(torch.rand(()) < 0.5)]
            target = (options or {}).get("target", drawn)
            if target not in CHOICE_TARGETS:
                raise ConfigError(f"target must be one of {CHOICE_TARGETS}, got {target!r}")
            self.target = target
            self.cube = self.cubes[target]  # what PickCube's evaluate(), reward and the planner act on

        def _get_obs_extra(self, info: dict):
            # Both cubes in a fixed order and nothing of the target (PickCube's obj_pose would be the target's, and
            # its is_grasped says whether the *target* is held: here, whether either cube is).
            obs = dict(
                is_grasped=info["red_grasped"] | info["blue_grasped"],
                tcp_pose=self.agent.tcp_pose.raw_pose,
                goal_pos=self.goal_site.pose.p,
            )
            if "state" in self.obs_mode:
                for name in CHOICE_TARGETS:
                    c = self.cubes[name]
                    obs[f"{name}_pose"] = c.pose.raw_pose
                    obs[f"tcp_to_{name}_pos"] = c.pose.p - self.agent.tcp_pose.p
                    obs[f"{name}_to_goal_pos"] = self.goal_site.pose.p - c.pose.p
            return obs

        def evaluate(self):
            import torch

            out = super().evaluate()  # success: the named cube (self.cube) at the goal, the robot static
            for name in CHOICE_TARGETS:
                d = torch.linalg.norm(self.goal_site.pose.p - self.cubes[name].pose.p, axis=1)
                out[f"{name}_placed"] = d <= self.goal_thresh
                out[f"{name}_grasped"] = self.agent.is_grasping(self.cubes[name])
            return out

    register_env(CHOICE_ENV, max_episode_steps=50, override=True)(PickCubeChoiceEnv)
    _registered[CHOICE_ENV] = "PickCube-v1"
    return CHOICE_ENV


def _place_in(b: int, centre, half: float, taken: list, clearance: float, tries: int = 200):
    """(b, 2) xy uniform in the square of half-side ``half`` around ``centre``, at least ``clearance`` from every
    xy in ``taken``: rejection sampling from the episode's generator; if no draw clears in ``tries`` the last is
    kept, which 200 tries make vanishingly rare for the few objects placed here."""
    import torch

    xy = torch.zeros((b, 2))
    todo = torch.ones(b, dtype=torch.bool)
    for _ in range(tries):
        cand = (torch.rand((b, 2)) * 2 - 1) * half + centre
        ok = torch.ones(b, dtype=torch.bool)
        for t in taken:
            ok &= torch.linalg.norm(cand - t, dim=1) >= clearance
        xy[todo] = cand[todo]
        todo &= ~ok
        if not todo.any():
            break
    return xy
