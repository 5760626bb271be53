"""Closed-loop evaluation on ManiSkill: ``rollout(policy, env_id, seeds) -> metrics (+ videos)``.

The environment runs the CPU simulation in ``state`` observation mode; the demo camera is rendered
only when the policy needs a frame (its image window, or a fast-reasoning step), so a policy that
reasons once per chunk does not pay for rendering every step. The observations are built exactly as
the demonstrations recorded them (:func:`motvla.sim.demos.robot_state`, the privileged state and the same camera).

Per episode: ``success_once`` (success at any step), ``success_at_end`` (at the last step), the
number of steps, actions outside the action space (clipped and counted), and an ``error`` when the
policy or the simulator failed; a failed episode counts as unsuccessful and the evaluation goes on
(the environment is rebuilt after a crash). Evaluation seeds start at
:data:`motvla.sim.demos.EVAL_SEED_START`, disjoint from every demonstration seed.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from motvla.core.errors import CheckpointError, ConfigError, DivergedError
from motvla.sim.demos import EVAL_SEED_START, image_obs_extra, robot_state
from motvla.sim.env import RENDER_HINT, SimulatorUnavailable, camera_record, make_env
from motvla.sim.intervals import wilson
from motvla.sim.tasks import task


class RolloutSpec(Protocol):
    """What a rollout reads of a policy's description (:class:`motvla.inference.spec.PolicySpec` has it all): the
    task and camera it was trained on, the scene, and what it observes. A multitask ``PolicySpec`` also has
    ``tasks`` (read with ``getattr``: a spec without it is one task's), and the rollout reads its env's task's."""

    env_id: str | None
    control_mode: str | None
    image_size: int | None
    camera: dict[str, Any] | str | None
    scene: dict[str, Any] | None
    extra_layout: dict[str, Any] | None
    state_keys: tuple[str, ...]


@dataclass(frozen=True)
class ScriptedSpec:
    """A :class:`RolloutSpec` for a policy that was not trained (a scripted or an oracle one): the task's own
    control mode and scene unless given, the state and the extra observed."""

    env_id: str | None = None
    control_mode: str | None = None
    image_size: int | None = None
    camera: dict[str, Any] | str | None = "unrecorded"
    scene: dict[str, Any] | None = None
    extra_layout: dict[str, Any] | None = None
    state_keys: tuple[str, ...] = ("state", "extra")


class RolloutPolicy(Protocol):
    """What a rollout needs of a policy: a local :class:`motvla.inference.policy.Policy`, a
    :class:`motvla.serving.client.RemotePolicy`, or any object with these. ``spec`` is None for a policy served by
    another openpi server (nothing recorded: the rollout's arguments and the task's defaults decide);
    ``reasoning`` is the last decoded motion step (None if it does not reason), ``choices`` a target-token
    policy's weights on the candidates, one per plan (empty otherwise)."""

    spec: RolloutSpec | None
    reasoning: str | None
    choices: list

    def reset(self, task_prompt: str | None = None, seed: int | None = None) -> None: ...

    def needs_image(self) -> bool: ...

    def act(self, obs: dict[str, Any]) -> np.ndarray: ...


@dataclass
class EpisodeResult:
    seed: int
    success_once: bool = False
    success_at_end: bool = False
    steps: int = 0
    clipped_steps: int = 0
    error: str | None = None
    reasoning: list[str] = field(default_factory=list)
    """The fast-reasoning text each time it changed (the motion steps the policy went through)."""
    target: str | None = None
    """A language-steered task's target, named in the episode's prompt."""
    placed: list[str] = field(default_factory=list)
    """A steered task's objects (targets) that reached the goal at some step, whichever the prompt named."""
    choice: list[float] | None = None
    """A policy with a target token: its weights on the candidate objects (``target_parts`` order), averaged over the
    episode's plans: which object it took the words to name, apart from whether it then reached it."""


def eval_seeds(n: int, start: int = EVAL_SEED_START, training: bool = False) -> list[int]:
    """Seeds ``start .. start + n``: unseen ones (>= EVAL_SEED_START), or with ``training`` the demos' own seeds
    (below it), for the check that a policy solves the scenes it was trained on."""
    if training:
        if start < 0 or start + n > EVAL_SEED_START:
            raise ConfigError(f"training seeds are in [0, {EVAL_SEED_START}), got {start} .. {start + n}")
        return list(range(start, start + n))
    if start < EVAL_SEED_START:
        raise ConfigError(
            f"evaluation seeds must be >= {EVAL_SEED_START} (below are demonstration seeds), got {start}; "
            "to play the demos' own seeds (a correctness check), ask for training seeds (training_seeds: true)"
        )
    return list(range(start, start + n))


def observe(env, obs, render: bool, extra: bool = True) -> dict[str, Any]:
    """The policy's observation from a ``state``-mode ManiSkill env: robot state, privileged state, the image-mode
    extra (:func:`motvla.sim.demos.image_obs_extra`; None unless ``extra``: it evaluates the task once more), rgb."""
    u = env.unwrapped
    out: dict[str, Any] = {
        "state": robot_state(env),
        "extra": image_obs_extra(env)[0] if extra else None,
        "privileged": np.asarray(obs[0].cpu().numpy() if hasattr(obs, "cpu") else obs, np.float32).reshape(
            -1
        ),
        "rgb": None,
    }
    if render:
        try:
            data = u._get_obs_sensor_data()
        except RuntimeError as e:
            raise SimulatorUnavailable(f"rendering failed: {e}. {RENDER_HINT}") from e
        out["rgb"] = next(iter(data.values()))["rgb"][0].cpu().numpy().astype(np.uint8)
    return out


def _check_extra(spec: RolloutSpec | None, env, env_id: str) -> None:
    """A policy that reads the image-mode extra gets the layout it was trained on, or the rollout stops, named."""
    want = None if spec is None else spec.extra_layout
    if want is None or "extra" not in spec.state_keys:
        return
    env.reset(seed=EVAL_SEED_START)
    have = image_obs_extra(env)[1]
    if have != want:
        raise ConfigError(
            f"this policy reads {env_id}'s image-mode extra laid out as {want}, but the environment gives {have}: "
            "evaluate it on the task it was trained on, or regenerate the demos and retrain stage 2"
        )


def _item(x) -> Any:
    return x.item() if hasattr(x, "item") else x


def rollout(
    policy: RolloutPolicy,
    env_id: str,
    seeds: Iterable[int],
    *,
    max_steps: int | None = None,
    image_size: int | None = None,
    control_mode: str | None = None,
    video_episodes: int = 0,
    progress: bool = True,
    make: Callable[..., Any] | None = None,
    target: str | None = None,
    distractors: int | None = None,
) -> dict[str, Any]:
    """Runs one episode per seed; returns aggregate metrics, the per-episode results and videos.

    Args:
        policy: a :class:`RolloutPolicy` (a :class:`motvla.inference.policy.Policy`, a served one, a scripted one).
        max_steps: episode length (default: the task's ``eval_steps``; ManiSkill's registered limit is
            shorter than the demos).
        image_size: camera resolution (default: the policy's, i.e. the demos').
        video_episodes: the first N episodes are rendered every step and returned as (T, H, W, 3) videos.
        make: environment factory (default :func:`motvla.sim.env.make_env`); tests inject failures here.
        target: a language-steered task's target for every seed (default: the one each seed draws); the
            policy is given the task's canonical prompt naming it.
        distractors: distractor cubes in the scene (default: the policy's training scene, ``policy.scene``).
    """
    from tqdm.auto import tqdm

    seeds = list(seeds)
    spec = task(env_id)
    max_steps = max_steps or spec.eval_steps
    trained = policy.spec  # None: a policy that records nothing (another openpi server's)
    task_prompt = None
    if trained is not None and getattr(
        trained, "tasks", ()
    ):  # a multitask policy: this env's task, by its prompt
        if env_id not in trained.task_env_ids():
            raise ConfigError(
                f"this multitask policy has no task on {env_id}; its tasks are on {trained.task_env_ids()}"
            )
        trained = trained.for_task(env_id)
        task_prompt = trained.task_prompts[0] if trained.task_prompts else None
        if task_prompt is None:
            raise CheckpointError(f"the multitask policy's task {env_id} records no prompt to name it by")
    image_size = image_size or (trained and trained.image_size) or 64
    control_mode = control_mode or (trained and trained.control_mode) or spec.control_mode
    make = make or make_env
    if target is not None and target not in spec.targets:
        raise ConfigError(f"{env_id} has no target {target!r} (its targets: {list(spec.targets) or 'none'})")
    if distractors is None:
        distractors = ((trained and trained.scene) or {}).get("distractors", 0)
    scene_kw = {"distractors": distractors} if distractors else {}
    trained_camera = "unrecorded" if trained is None else trained.camera
    if trained_camera != "unrecorded" and trained.env_id == env_id:
        now = camera_record(env_id)
        if trained_camera != now:
            raise CheckpointError(
                f"this policy was trained on {env_id} frames from the camera {trained_camera}, but the task's "
                f"demo camera is now {now} (motvla.sim.tasks): regenerate the demos (`motvla data default`) "
                "and retrain stage 2, or evaluate with the code version it was trained with."
            )

    def build():
        return make(
            env_id,
            obs_mode="state",
            control_mode=control_mode,
            image_size=image_size,
            max_episode_steps=max_steps,
            **scene_kw,
        )

    env = build()  # an unusable simulator fails here, with the doctor's message
    reads_extra = trained is None or "extra" in trained.state_keys  # unknown: give it
    _check_extra(trained, env, env_id)  # and a policy trained on another observation here, before any episode
    results: list[EpisodeResult] = []
    videos: list[np.ndarray] = []
    t_start = time.perf_counter()
    bar = tqdm(seeds, desc=f"rollout {env_id}", unit="episode", disable=not progress)
    for i, seed in enumerate(bar):
        res = EpisodeResult(seed=seed)
        record = i < video_episodes
        frames: list[np.ndarray] = []
        try:
            if env is None:
                env = build()
            obs, info = env.reset(seed=seed, **({"options": {"target": target}} if target else {}))
            if spec.targets:  # the prompt names the episode's target
                res.target = env.unwrapped.target
                policy.reset(task_prompt=spec.texts(res.target)[1][0], seed=seed)
            elif task_prompt is not None:  # a multitask policy's task, by its prompt
                policy.reset(task_prompt=task_prompt, seed=seed)
            else:
                policy.reset(seed=seed)
            low, high = env.action_space.low, env.action_space.high
            for _ in range(max_steps):
                o = observe(env, obs, render=record or policy.needs_image(), extra=reads_extra)
                if record:
                    frames.append(o["rgb"])
                action = np.asarray(policy.act(o), np.float32).reshape(low.shape)
                if not np.all(np.isfinite(action)):
                    raise DivergedError(
                        f"the policy returned a non-finite action at step {res.steps}: {action}"
                    )
                clipped = np.clip(action, low, high)
                res.clipped_steps += int(not np.array_equal(clipped, action))
                obs, _, terminated, truncated, info = env.step(clipped)
                res.steps += 1
                text = policy.reasoning
                if text is not None and (not res.reasoning or res.reasoning[-1] != text):
                    res.reasoning.append(text)
                res.success_once |= bool(_item(info.get("success", False)))
                for name in spec.targets:
                    if name not in res.placed and bool(_item(info.get(f"{name}_placed", False))):
                        res.placed.append(name)
                if bool(_item(terminated)) and not bool(_item(info.get("success", False))):
                    break  # a failure state ends the episode
                if bool(_item(truncated)):
                    break
            res.success_at_end = bool(_item(info.get("success", False)))
            choices = policy.choices
            if choices:
                res.choice = [round(float(w), 4) for w in np.mean(choices, 0)]
        except FloatingPointError as e:
            res.error = f"policy: {e}"
        except Exception as e:  # a crashed simulator, renderer or policy: report it, rebuild the env, go on
            res.error = f"render: {e}" if isinstance(e, SimulatorUnavailable) else f"{type(e).__name__}: {e}"
            if env is not None:
                with contextlib.suppress(Exception):
                    env.close()
            env = None
        if res.error:
            res.success_once = res.success_at_end = False
        results.append(res)
        if record and frames:
            videos.append(np.stack(frames))
        n = len(results)
        bar.set_postfix(
            success=f"{sum(r.success_once for r in results) / n:.2f}",
            errors=sum(bool(r.error) for r in results),
        )
    bar.close()
    if env is not None:
        env.close()
    return summarize(env_id, [asdict(r) for r in results], time.perf_counter() - t_start, videos)


def summarize(env_id: str, per_episode: list[dict[str, Any]], seconds: float, videos: list) -> dict[str, Any]:
    """The aggregate metrics of one task's episodes (``EpisodeResult`` dicts, in seed order)."""
    n = max(1, len(per_episode))
    env_steps = sum(e["steps"] for e in per_episode)
    once, end = (sum(e[k] for e in per_episode) for k in ("success_once", "success_at_end"))
    steering = _steering(per_episode)
    return {
        "env_id": env_id,
        "episodes": len(per_episode),
        "success_once": once / n,
        "success_once_ci95": wilson(once, len(per_episode)),
        "success_at_end": end / n,
        "success_at_end_ci95": wilson(end, len(per_episode)),
        "errors": sum(bool(e["error"]) for e in per_episode),
        "clipped_steps": sum(e["clipped_steps"] for e in per_episode),
        "env_steps": env_steps,
        "seconds": seconds,
        "env_steps_per_s": env_steps / seconds if seconds > 0 else 0.0,
        **({"steering": steering} if steering else {}),
        "per_episode": per_episode,
        "videos": videos,
    }


def _steering(per_episode: list[dict[str, Any]]) -> dict[str, Any] | None:
    """A language-steered task's figures per named target: episodes, success (the named object at the goal),
    episodes in which some object reached the goal, and ``follows``: the share of those in which it was the named
    one (with its Wilson interval). A policy that ignores the words sits near 1 / (number of objects)."""
    named = [e for e in per_episode if e.get("target")]
    if not named:
        return None
    out: dict[str, Any] = {}
    for t in sorted({e["target"] for e in named}):
        eps = [e for e in named if e["target"] == t]
        moved = [e for e in eps if e.get("placed")]
        right = sum(e["placed"][0] == t for e in moved)  # the first object to reach the goal
        out[t] = {
            "episodes": len(eps),
            "success_once": sum(e["success_once"] for e in eps) / len(eps),
            "some_object_placed": len(moved),
            "follows": right / len(moved) if moved else None,
            "follows_ci95": wilson(right, len(moved)) if moved else None,
        }
        choices = [e["choice"] for e in eps if e.get("choice")]
        if choices:  # what the target token took the words to name, per candidate
            out[t]["choice"] = [round(float(w), 3) for w in np.mean(choices, 0)]
    return out


def format_results(results: list[dict[str, Any]]) -> str:
    """A small table: task, episodes, success_once and success_at_end with their 95% Wilson intervals, errors."""

    def cell(r: dict[str, Any], k: str) -> str:
        lo, hi = r[f"{k}_ci95"]
        return f"{r[k]:.2f} [{lo:.2f}, {hi:.2f}]"

    lines = [
        f"{'task':24s} {'episodes':>8s} {'success_once (95% CI)':>22s} {'success_at_end (95% CI)':>24s} {'errors':>7s}"
    ]
    for r in results:
        lines.append(
            f"{r['env_id']:24s} {r['episodes']:8d} {cell(r, 'success_once'):>22s} {cell(r, 'success_at_end'):>24s} "
            f"{r['errors']:7d}"
        )
    for r in results:
        for t, s in (r.get("steering") or {}).items():
            f = (
                "n/a"
                if s["follows"] is None
                else "{:.2f} [{:.2f}, {:.2f}]".format(s["follows"], *s["follows_ci95"])
            )
            lines.append(
                f"  {r['env_id']} prompt names {t}: success {s['success_once']:.2f} of {s['episodes']}; an object "
                f"reached the goal in {s['some_object_placed']}, the named one first in {f}"
                + (f"; the target token's weights on the candidates {s['choice']}" if s.get("choice") else "")
            )
    return "\n".join(lines)
