"""Robot-scene descriptions: general-knowledge VQA about demo frames, written from the simulator's privileged state.

Stage 0's general data beside the procedural shapes (the role general VQA plays for the paper's pre-trained
generalist): for a demo frame, which objects are on the table and their colours, where an object is relative to
the gripper and to the other object, whether it lies on the table or is lifted, and whether the gripper is open,
closed or holding something, each in several phrasings. The answers come from the privileged state the episode
recorded with the frame (ManiSkill's ``state`` observation, whose layout per task is :data:`LAYOUTS`), never from
the motion-step labels: those are the domain expert's targets (stage 1), and no answer here is a motion step.

Directions are the robot's: ``in front of`` is away from the robot's base (+x), ``left`` is the robot's left
(+y), ``above`` is up (+z). A relation names the axis along which the two positions differ most, and only when
they differ by more than :data:`NEAR`; closer than that an object is "at" the other.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from motvla.core.errors import ConfigError, DataError
from motvla.data.formats import Episode, VQASample

NEAR = 0.03
"""Metres: two positions closer than this along every axis are "at" each other (a cube is 4 cm wide)."""
LIFTED = 0.015
"""Metres above its resting height from which a cube counts as lifted off what it rests on."""
OPEN_GAP = 0.07
"""Finger gap (sum of the two finger joints, 0.08 fully open) above which the gripper counts as open."""
SOURCE = "robot_scenes"


@dataclass(frozen=True)
class Layout:
    """Where a task's privileged state keeps what the descriptions read: slices of ManiSkill's flattened ``state``
    observation (``qpos``, ``qvel``, then the task's ``_get_obs_extra`` in its order)."""

    qpos: slice
    tcp_pose: slice
    objects: dict[str, slice]
    """Object name -> its pose (position xyz, quaternion wxyz)."""
    is_grasped: int | None = None
    """Index of the task's own ``is_grasped`` flag (PickCube), or None (then read from the gripper and cube)."""
    target: str = "red cube"
    """The object the gripper picks (what "holding" refers to)."""
    width: int = 0
    """Length of the whole state vector (checked against the episode)."""


LAYOUTS: dict[str, Layout] = {
    # qpos 9, qvel 9, is_grasped 1, tcp_pose 7, goal_pos 3, obj_pose 7, tcp_to_obj 3, obj_to_goal 3
    # (the goal marker is hidden from the cameras, so it is not described)
    "PickCube-v1": Layout(
        qpos=slice(0, 9),
        tcp_pose=slice(19, 26),
        objects={"red cube": slice(29, 36)},
        is_grasped=18,
        width=42,
    ),
    # qpos 9, qvel 9, tcp_pose 7, cubeA_pose 7 (red), cubeB_pose 7 (green), tcp_to_cubeA 3, tcp_to_cubeB 3,
    # cubeA_to_cubeB 3
    "StackCube-v1": Layout(
        qpos=slice(0, 9),
        tcp_pose=slice(18, 25),
        objects={"red cube": slice(25, 32), "green cube": slice(32, 39)},
        width=48,
    ),
}
CUBE_HALF = {"PickCube-v1": 0.02, "StackCube-v1": 0.02}
"""Half the cube's edge (its resting height on the table)."""


def layout(env_id: str) -> Layout:
    if env_id not in LAYOUTS:
        raise ConfigError(
            f"no privileged-state layout for {env_id!r} (robot-scene descriptions exist for {sorted(LAYOUTS)})"
        )
    return LAYOUTS[env_id]


@dataclass
class Scene:
    """What one frame's privileged state says, in the terms the descriptions use."""

    tcp: np.ndarray
    objects: dict[str, np.ndarray]
    """Object name -> position (3,)."""
    gripper: str
    """``open``, ``closed`` or ``holding``."""
    target: str
    rest: float
    gap: float = 0.0
    """Finger gap in metres (the sum of the two finger joints, 0.08 fully open)."""

    @classmethod
    def from_state(cls, env_id: str, priv: np.ndarray) -> Scene:
        lay = layout(env_id)
        if priv.shape != (lay.width,):
            raise DataError(
                f"{env_id}'s privileged state has {lay.width} values (ManiSkill's state observation), "
                f"got shape {priv.shape}; were the demos recorded with another ManiSkill version?"
            )
        tcp = priv[lay.tcp_pose][:3].astype(np.float64)
        objects = {k: priv[s][:3].astype(np.float64) for k, s in lay.objects.items()}
        gap = float(priv[lay.qpos][7] + priv[lay.qpos][8])
        target = objects[lay.target]
        rest = CUBE_HALF[env_id]
        if lay.is_grasped is not None:
            held = priv[lay.is_grasped] > 0.5
        else:  # between the fingers, fingers closed on it (not fully shut), and off its resting height
            held = np.abs(target - tcp).max() < 0.02 and 0.02 < gap < OPEN_GAP
        gripper = "holding" if held else ("open" if gap > OPEN_GAP else "closed")
        return cls(tcp=tcp, objects=objects, gripper=gripper, target=lay.target, rest=rest, gap=gap)

    def support(self, name: str) -> str:
        """What object ``name`` rests on: ``table``, another object's name, or ``air`` (lifted)."""
        p = self.objects[name]
        for other, q in self.objects.items():
            if (
                other != name
                and np.abs(p[:2] - q[:2]).max() < 0.02
                and abs(p[2] - q[2] - 2 * self.rest) < 0.01
            ):
                return other
        return "table" if p[2] < self.rest + LIFTED else "air"


def relation(a: np.ndarray, b: np.ndarray) -> str | None:
    """Where position ``a`` is relative to ``b`` in the robot's directions (``above`` ...), ``None`` if at it."""
    d = a - b
    axis = int(np.argmax(np.abs(d)))
    if abs(d[axis]) < NEAR:
        return None
    return (("behind", "in front of"), ("to the right of", "to the left of"), ("below", "above"))[axis][
        int(d[axis] > 0)
    ]


_NUMBER = ("No", "One", "Two", "Three")

_OBJECTS_Q = (
    "What objects are on the table?",
    "Which objects can you see on the table?",
    "Name the objects on the table.",
    "What is on the table in front of the robot?",
)
_COUNT_Q = ("How many cubes are there?", "How many cubes are on the table?", "Count the cubes in the scene.")
_GRIPPER_Q = (
    "Is the gripper open or closed?",
    "What is the state of the robot's gripper?",
    "Is the robot holding anything?",
    "Describe the gripper.",
)
_SUPPORT_Q = (
    "Is the {o} on the table or lifted?",
    "Where does the {o} rest?",
    "Is the {o} lying on the table?",
)
_TO_GRIPPER_Q = (
    "Where is the {o} relative to the gripper?",
    "Where is the {o} compared to the gripper?",
    "In which direction from the gripper is the {o}?",
)
_TO_OBJECT_Q = ("Where is the {o} relative to the {p}?", "Where is the {o} compared to the {p}?")
_CLOSER_Q = ("Which cube is closer to the gripper?", "Which object is nearest to the gripper?")
_COLOUR_Q = ("What colour is the cube?", "What colour is the cube on the table?")
_DESCRIBE_Q = ("Describe the scene in detail.", "Describe what you see.", "What is happening in this scene?")


def _cap(s: str) -> str:
    return s[0].upper() + s[1:]


def _gripper_answer(sc: Scene) -> str:
    if sc.gripper == "holding":
        return f"The gripper is holding the {sc.target}."
    return f"The gripper is {sc.gripper}."


def _support_answer(sc: Scene, name: str) -> str:
    s = sc.support(name)
    if s == "table":
        return "It is on the table."
    if s == "air":
        return "It is lifted above the table."
    return f"It is on the {s}."


def _relation_answer(sc: Scene, name: str, ref: str) -> str:
    p = sc.objects[name]
    q = sc.tcp if ref == "gripper" else sc.objects[ref]
    if ref != "gripper" and sc.support(name) == ref:
        return f"It is on top of the {ref}."
    r = relation(p, q)
    if r is None:
        return (
            "It is in the gripper."
            if ref == "gripper" and sc.gripper == "holding"
            else f"It is at the {ref}."
        )
    return f"It is {r} the {ref}."


def _describe(sc: Scene) -> str:
    names = list(sc.objects)
    listed = " and ".join(f"a {n}" for n in names)
    parts = [f"There is {listed} in front of the robot."]
    for n in names:
        rel = _relation_answer(sc, n, "gripper")[len("It is ") : -1]
        support = _support_answer(sc, n)[len("It is ") : -1]
        parts.append(f"The {n} is {support}, {rel}.")
    parts.append(_gripper_answer(sc))
    return " ".join(parts)


def scene_questions(sc: Scene) -> list[tuple[str, tuple[str, ...], str, str]]:
    """Every (kind, phrasings, answer, mode) this scene answers. ``fast`` answers are short (decodable by the
    queries); the description is ``slow`` (dialogue)."""
    names = list(sc.objects)
    out = [
        ("objects", _OBJECTS_Q, _cap(" and ".join(f"a {n}" for n in names)) + ".", "fast"),
        ("count", _COUNT_Q, f"{_NUMBER[len(names)]}.", "fast"),
        ("gripper", _GRIPPER_Q, _gripper_answer(sc), "fast"),
        ("describe", _DESCRIBE_Q, _describe(sc), "slow"),
    ]
    for n in names:
        out.append((f"support/{n}", tuple(q.format(o=n) for q in _SUPPORT_Q), _support_answer(sc, n), "fast"))
        out.append(
            (
                f"to_gripper/{n}",
                tuple(q.format(o=n) for q in _TO_GRIPPER_Q),
                _relation_answer(sc, n, "gripper"),
                "fast",
            )
        )
    if len(names) == 1:
        out.append(("colour", _COLOUR_Q, f"It is {names[0].split()[0]}.", "fast"))
    else:
        a, b = names[0], names[1]
        out.append(
            (
                f"to_object/{a}",
                tuple(q.format(o=a, p=b) for q in _TO_OBJECT_Q),
                _relation_answer(sc, a, b),
                "fast",
            )
        )
        da, db = (float(np.linalg.norm(sc.objects[k] - sc.tcp)) for k in (a, b))
        if abs(da - db) > NEAR:
            out.append(("closer", _CLOSER_Q, f"The {a if da < db else b}.", "fast"))
    return out


SCENE_OBJECTS = ("red cube", "green cube")
"""The objects :func:`scene_vector` has slots for, in its order (a task's other objects are not in it)."""
SCENE_FIELDS = (
    "gripper x",
    "gripper y",
    "gripper z",
    *(f"{o} {a}" for o in SCENE_OBJECTS for a in "xyz"),
    *(f"{o} - gripper {a}" for o in SCENE_OBJECTS for a in "xyz"),
    "finger gap",
    *(f"{o} height" for o in SCENE_OBJECTS),
    "holding",
)
"""The names of :func:`scene_vector`'s entries."""
DECIMETRE = 10.0
"""Positions and lengths are given in decimetres, so that every entry is of order one (the table region is
about 3 dm across)."""


def scene_vector(sc: Scene) -> np.ndarray:
    """The frame's scene quantities (:data:`SCENE_FIELDS`), float32, NaN for an object the task lacks: the
    gripper's position, each cube's position and its offset from the gripper (decimetres, world frame), the
    finger gap (decimetres), each cube's height above its resting height, and whether the gripper holds the
    target. What the descriptions' answers are made of, as numbers: the target of stage 0's auxiliary scene loss,
    which teaches the vision tower to locate what the questions ask about."""
    v = [*sc.tcp]
    rel, heights = [], []
    for o in SCENE_OBJECTS:
        p = sc.objects.get(o)
        if p is None:
            v += [np.nan] * 3
            rel += [np.nan] * 3
            heights.append(np.nan)
        else:
            v += [*p]
            rel += [*(p - sc.tcp)]
            heights.append(p[2] - sc.rest)
    v += rel
    out = np.asarray(v, dtype=np.float64) * DECIMETRE
    tail = np.asarray([sc.gap, *heights], dtype=np.float64) * DECIMETRE
    return np.concatenate([out, tail, [float(sc.gripper == "holding")]]).astype(np.float32)


def episode_scene_samples(ep: Episode, stride: int, per_frame: int = 2, seed: int = 0) -> Iterator[VQASample]:
    """``per_frame`` scene questions (distinct kinds, random phrasings) on every ``stride``-th frame of ``ep``,
    drawn from ``(seed, episode seed, frame)`` alone (a set regenerates bit for bit)."""
    if ep.privileged is None:
        raise DataError(f"episode {ep.key} has no privileged state: scene descriptions are written from it")
    for t in range(0, len(ep.step), stride):
        sc = Scene.from_state(ep.env_id, ep.privileged[t])
        qs = scene_questions(sc)
        vec = scene_vector(sc)
        rng = np.random.default_rng([seed, ep.seed, t])
        for j in rng.choice(len(qs), size=min(per_frame, len(qs)), replace=False):
            kind, phrasings, answer, mode = qs[int(j)]
            yield VQASample(
                key=f"scene-{ep.key}-t{t:04d}-{kind.replace('/', '-').replace(' ', '_')}",
                prompt=str(phrasings[int(rng.integers(len(phrasings)))]),
                answer=answer,
                source=SOURCE,
                mode=mode,
                images=[ep.rgb[t]],
                scene=vec,
            )
