"""What a trained policy is, in one typed place: :class:`PolicySpec`.

Stage 2 writes it into its checkpoints (the ``motvla`` section), ``motvla export`` into ``policy.json``,
``motvla serve`` into its metadata (the spec plus the server's own fields), and everything that acts reads it back
through :meth:`PolicySpec.from_dict`: :class:`~motvla.inference.policy.Policy`, the server, the
:class:`~motvla.serving.client.RemotePolicy` and, through :class:`motvla.sim.rollout.RolloutSpec` (a protocol the
spec meets), the rollout. :meth:`PolicySpec.from_dict`
is the one place where the defaults for what older checkpoints did not record live, and where a malformed file is
refused key by key before anything is allocated (:class:`~motvla.core.errors.CheckpointError` naming the file and
the key).

A multitask policy (one action expert over several tasks) lists its tasks (``tasks``: each with its env, action
space, prompts and statistics); the top-level fields are its first task's. Room to grow: real-time chunking an
execution mode; each is a new field here with its default for the specs written before it, and nothing else reads a
policy's description.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import numbers
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from motvla.core.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from motvla.model.action_config import ActionExpertConfig

log = logging.getLogger("motvla.inference.spec")

HDE_SOURCES = ("online", "cache", "none")
"""Where stage 2 took h^DE from: the backbone inside the step, a feature cache, or nowhere (the DP baseline)."""
CONDITIONING = ("domain_expert", "generalist")
SAMPLERS = ("ddim", "ddpm")
MAX_TRAIN_TIMESTEPS = 10_000
"""The most diffusion steps a policy config may declare: the schedulers allocate a table per step, so the number is
read from the file before it sizes anything. DDPM used 1,000 and diffusion policy 100 (this project's default); ten
times the largest in use is room for any real schedule and refuses a corrupt ``1e9``."""
UNRECORDED = "unrecorded"
"""``camera`` of a spec written before the demo camera was recorded: rollouts cannot check it."""
DEFAULT_N_ACTION_STEPS = 8
"""Actions executed per denoised chunk when the spec records none (stage-2 checkpoints before export); a chunk
shorter than that executes whole."""
PROVENANCE = ("stage", "exported_from", "ema_state_dict", "schedule_total")
"""Keys beside the spec in a checkpoint's ``motvla`` section or a ``policy.json``: not part of what the policy is."""

HDE = Literal["online", "cache", "none"]
Conditioning = Literal["domain_expert", "generalist"]
SamplerName = Literal["ddim", "ddpm"]


@dataclass(frozen=True)
class BackboneRef:
    """The stage-1 (or, for the generalist-only baseline, stage-0) checkpoint a policy reasons with."""

    path: str | None = None
    """The checkpoint (a training run's) or ``backbone`` (an exported policy's own directory)."""
    trained_hash: str | None = None
    """SHA-256 of the trained backbone: a backbone that now holds other weights is refused."""
    stage: str = "de_sft"
    base_hash: str | None = None
    global_step: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TaskSpec:
    """One task of a multitask policy (one action expert trained over several tasks' demos): what its observations
    and actions are scaled by and where it runs. Its state is padded with zeros to the expert's ``state_dim`` and
    its actions are the first ``action_dim`` of the expert's (a mixture pads narrower tasks to the widest)."""

    name: str
    normalization: dict[str, dict[str, list[float]]]
    env_id: str | None = None
    control_mode: str | None = None
    task_prompts: tuple[str, ...] = ()
    camera: dict[str, Any] | str | None = UNRECORDED
    scene: dict[str, Any] | None = None
    extra_layout: dict[str, Any] | None = None

    @property
    def action_dim(self) -> int:
        return len(self.normalization["actions"]["min"])

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["task_prompts"] = list(self.task_prompts)
        return d


@dataclass(frozen=True)
class PolicySpec:
    """A trained policy's description: everything but its weights. Frozen (the containers it holds are copies
    made by :meth:`from_dict`; treat them as read-only); :meth:`replace` makes a changed copy (a command's
    ``--n_action_steps``)."""

    action_expert: ActionExpertConfig
    scheduler: dict[str, Any]
    """The diffusers scheduler config stage 2 trained with (``num_train_timesteps``, ``beta_schedule``, ...)."""
    normalization: dict[str, dict[str, list[float]]]
    """Per-key min / max statistics of the training data: each of ``state_keys``, and ``actions``."""
    state_keys: tuple[str, ...]
    hde: HDE
    conditioning: Conditioning = "domain_expert"
    backbone: BackboneRef | None = None
    backbone_image_size: int | None = None
    env_id: str | None = None
    control_mode: str | None = None
    image_size: int | None = None
    """The demos' camera resolution (square), which ``obs['rgb']`` must have."""
    camera: dict[str, Any] | str | None = UNRECORDED
    """The demo camera of the training frames (the episode manifest's ``camera``; None: the env's own)."""
    scene: dict[str, Any] | None = None
    """The training demos' added objects (:func:`motvla.sim.envs.scene_record`; None: the task's own scene)."""
    extra_layout: dict[str, Any] | None = None
    """The layout of the image-mode extra the policy reads (``state_keys`` with ``extra``)."""
    task_prompts: tuple[str, ...] = ()
    sampler: SamplerName = "ddim"
    num_inference_steps: int = 10
    n_action_steps: int = DEFAULT_N_ACTION_STEPS
    reason_every: int | None = None
    """Environment steps between fast-reasoning calls (None: once per chunk)."""
    tasks: tuple[TaskSpec, ...] = ()
    """A multitask policy's tasks (the top-level fields are the first one's); empty: one task, the top-level
    fields (every spec written before multitask training)."""
    extras: dict[str, Any] = field(default_factory=dict, compare=False)
    """Keys of a newer spec this version does not know: kept, so that a re-export loses nothing."""

    # ------------------------------------------------------------------ reading and writing

    @classmethod
    def from_dict(cls, meta: Any, where: str) -> PolicySpec:
        """A spec from a checkpoint's ``motvla`` section, a ``policy.json`` or a server's metadata (``where``
        names it in errors). Each key is checked (type, range, and against the others: the statistics' widths
        against the expert's, the schedule against diffusers); nothing is allocated before."""
        from motvla.model.action_config import ActionExpertConfig

        def fail(key: str, problem: str) -> CheckpointError:
            return CheckpointError(f"{where}: {key} {problem}. Export the policy again (`motvla export`).")

        if not isinstance(meta, dict):
            raise CheckpointError(
                f"{where} holds a JSON {type(meta).__name__}, not an object: not a stage-2 policy config (export "
                "the policy again with `motvla export`)."
            )
        missing = [
            k for k in ("action_expert", "scheduler", "normalization", "state_keys", "hde") if k not in meta
        ]
        if missing:
            raise fail(", ".join(missing), "missing (a stage-2 policy config records each)")
        if meta.get("stage", "ae_dp") != "ae_dp":
            raise fail("stage", f"is {meta['stage']!r}, not 'ae_dp' (a stage-2 policy)")
        try:
            cfg = ActionExpertConfig.from_dict(meta["action_expert"])
        except ValueError as e:
            raise fail("action_expert", f"is not an action-expert config: {e}") from e
        sched = _scheduler(meta, fail)
        keys = meta["state_keys"]
        if not isinstance(keys, list | tuple) or not keys or not all(isinstance(x, str) for x in keys) or (
            len(set(keys)) != len(keys)
        ):  # fmt: skip
            raise fail(
                "state_keys", f'is {keys!r}; expected a non-empty list of distinct names, e.g. ["state"]'
            )
        hde, conditioning = meta["hde"], meta.get("conditioning", "domain_expert")
        if hde not in HDE_SOURCES:
            raise fail("hde", f"is {hde!r}; expected one of {list(HDE_SOURCES)}")
        if conditioning not in CONDITIONING:
            raise fail("conditioning", f"is {conditioning!r}; expected one of {list(CONDITIONING)}")
        if hde == "none" and cfg.hde_dim is not None:
            raise fail("hde", f"is 'none' but action_expert.hde_dim is {cfg.hde_dim}: the expert reads h^DE")
        tasks = _tasks(meta.get("tasks"), list(keys), cfg, fail)
        norm = _normalization(meta["normalization"], list(keys), cfg, fail, padded=bool(tasks))
        sampler = meta.get("sampler", "ddim")
        if sampler not in SAMPLERS:
            raise fail("sampler", f"is {sampler!r}; expected 'ddim' or 'ddpm'")
        _check_schedule_builds(sched, sampler, fail)
        steps = meta.get("num_inference_steps", 10)
        n = sched["num_train_timesteps"]
        if not _integer(steps) or not 1 <= steps <= n:
            raise fail("num_inference_steps", f"is {steps!r}; expected an int in [1, {n}] (scheduler.num_train_timesteps)")  # fmt: skip
        k = meta.get("n_action_steps")
        if k is not None and (not _integer(k) or not 1 <= k <= cfg.action_horizon):
            raise fail("n_action_steps", f"is {k!r}; expected an int in [1, {cfg.action_horizon}] (the action horizon)")  # fmt: skip
        r = meta.get("reason_every")
        if r is not None and (not _integer(r) or r < 1):
            raise fail("reason_every", f"is {r!r}; expected an int >= 1 or null")
        prompts = meta.get("task_prompts")
        if prompts is not None and (not isinstance(prompts, list | tuple) or not all(isinstance(x, str) for x in prompts)):  # fmt: skip
            raise fail("task_prompts", f"is {prompts!r}; expected a list of strings or null")
        for key in ("control_mode", "env_id"):
            if meta.get(key) is not None and not isinstance(meta[key], str):
                raise fail(key, f"is {meta[key]!r}; expected a string or null")
        for key in ("image_size", "backbone_image_size"):
            size = meta.get(key)
            if size is not None and (not _integer(size) or size < 1):
                raise fail(key, f"is {size!r}; expected a positive int or null")
        for key in ("scene", "extra_layout"):
            if meta.get(key) is not None and not isinstance(meta[key], dict):
                raise fail(key, f"is {meta[key]!r}; expected an object or null")
        camera = meta.get("camera", UNRECORDED)
        if camera is not None and not isinstance(camera, dict | str):
            raise fail("camera", f"is {camera!r}; expected an object, null or {UNRECORDED!r}")
        known = {f.name for f in dataclasses.fields(cls)} - {"extras"}
        extras = {k: v for k, v in meta.items() if k not in known and k not in PROVENANCE}
        if extras:
            log.warning("%s: keys this motvla does not know, kept as they are: %s", where, sorted(extras))
        return cls(
            action_expert=cfg,
            scheduler=copy.deepcopy(sched),
            normalization=copy.deepcopy(norm),
            state_keys=tuple(keys),
            hde=hde,
            conditioning=conditioning,
            backbone=_backbone(meta.get("backbone"), fail),
            backbone_image_size=meta.get("backbone_image_size"),
            env_id=meta.get("env_id"),
            control_mode=meta.get("control_mode"),
            image_size=meta.get("image_size"),
            camera=copy.deepcopy(camera),
            scene=copy.deepcopy(meta.get("scene")),
            extra_layout=copy.deepcopy(meta.get("extra_layout")),
            task_prompts=tuple(prompts or ()),
            sampler=sampler,
            num_inference_steps=steps,
            n_action_steps=min(DEFAULT_N_ACTION_STEPS, cfg.action_horizon) if k is None else k,
            reason_every=r,
            tasks=tasks,
            extras=copy.deepcopy(extras),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able data (what ``policy.json`` holds, and a checkpoint's ``motvla`` section beside the weights);
        :meth:`from_dict` of it gives this spec back."""
        return {
            **copy.deepcopy(self.extras),
            "action_expert": self.action_expert.to_dict(),
            "scheduler": copy.deepcopy(self.scheduler),
            "sampler": self.sampler,
            "num_inference_steps": self.num_inference_steps,
            "n_action_steps": self.n_action_steps,
            "reason_every": self.reason_every,
            "hde": self.hde,
            "conditioning": self.conditioning,
            "backbone": None if self.backbone is None else self.backbone.to_dict(),
            "backbone_image_size": self.backbone_image_size,
            "normalization": copy.deepcopy(self.normalization),
            "state_keys": list(self.state_keys),
            "env_id": self.env_id,
            "control_mode": self.control_mode,
            "image_size": self.image_size,
            "task_prompts": list(self.task_prompts),
            "camera": copy.deepcopy(self.camera),
            "scene": copy.deepcopy(self.scene),
            "extra_layout": copy.deepcopy(self.extra_layout),
            **({"tasks": [t.to_dict() for t in self.tasks]} if self.tasks else {}),
        }

    def replace(self, **changes: Any) -> PolicySpec:
        """A copy with ``changes`` (None values ignored: a command's unset options such as ``--n_action_steps``),
        whose execution settings are checked (:class:`~motvla.core.errors.ConfigError` naming the option)."""
        changes = {k: v for k, v in changes.items() if v is not None}
        if not changes:
            return self
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TypeError(f"PolicySpec has no field(s) {sorted(unknown)}")
        new = dataclasses.replace(self, **changes)
        new.check_execution()
        return new

    def check_execution(self) -> None:
        """The settings a command may change, against the rest of the spec."""
        h, n = self.action_expert.action_horizon, self.scheduler["num_train_timesteps"]
        if not _integer(self.n_action_steps) or not 1 <= self.n_action_steps <= h:
            raise ConfigError(
                f"n_action_steps must be in [1, {h}] (the action horizon), got {self.n_action_steps!r}"
            )
        if self.reason_every is not None and (not _integer(self.reason_every) or self.reason_every < 1):
            raise ConfigError(
                f"reason_every must be an int >= 1 (or unset: once per chunk), got {self.reason_every!r}"
            )
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"sampler must be one of {list(SAMPLERS)}, got {self.sampler!r}")
        if not _integer(self.num_inference_steps) or not 1 <= self.num_inference_steps <= n:
            raise ConfigError(
                f"num_inference_steps must be in [1, {n}] (the schedule's num_train_timesteps), got "
                f"{self.num_inference_steps!r}"
            )

    # ------------------------------------------------------------------ what follows from it

    @property
    def reasons(self) -> bool:
        """Whether the policy calls the backbone's fast reasoning (h^DE) while acting."""
        return self.hde != "none"

    @property
    def reads_extra(self) -> bool:
        return "extra" in self.state_keys

    @property
    def distractors(self) -> int:
        return int((self.scene or {}).get("distractors", 0))

    def state_dims(self) -> dict[str, int]:
        return {k: len(self.normalization[k]["min"]) for k in self.state_keys}

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    def task_env_ids(self) -> list[str]:
        """The environments the policy was trained on: every task's (a multitask policy), else its own (or none)."""
        if self.tasks:
            return [t.env_id for t in self.tasks if t.env_id]
        return [self.env_id] if self.env_id else []

    def for_task(self, name: str) -> PolicySpec:
        """This spec as the single-task spec of its task ``name`` (a task name or env id): the top-level fields
        that task's (what a rollout reads: control mode, camera, scene, prompts, statistics). A single-task spec
        is returned as it is when ``name`` is its task or env."""
        if not self.tasks:
            return self
        t = self.task(name)
        return dataclasses.replace(self, env_id=t.env_id, control_mode=t.control_mode, normalization=t.normalization,
                                   task_prompts=t.task_prompts, camera=t.camera, scene=t.scene,
                                   extra_layout=t.extra_layout, tasks=())  # fmt: skip

    def task(self, name: str | None = None, prompt: str | None = None) -> TaskSpec:
        """The task a policy acts for: the one named, else the one whose prompts hold ``prompt``, else (one task, or
        no choice given) the first. A single-task spec's one task is its top-level fields. Raises
        :class:`~motvla.core.errors.ConfigError` naming the tasks when neither picks one of several."""
        own = self.tasks or (
            TaskSpec(self.env_id or "task", self.normalization, self.env_id, self.control_mode, self.task_prompts,
                     self.camera, self.scene, self.extra_layout),
        )  # fmt: skip
        if name is not None:
            for t in own:
                if name in (t.name, t.env_id):
                    return t
            raise ConfigError(f"this policy has no task {name!r}; its tasks are {[t.name for t in own]}")
        if prompt is not None and len(own) > 1:
            hits = [t for t in own if prompt in t.task_prompts]
            if len(hits) == 1:
                return hits[0]
            raise ConfigError(
                f"the prompt {prompt!r} is none of this multitask policy's task prompts: name the task "
                f"(one of {[t.name for t in own]}) or use one of its prompts "
                f"({ {t.name: list(t.task_prompts[:1]) for t in own} })"
            )
        return own[0]


# ---------------------------------------------------------------------- the checks from_dict makes


def _integer(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _scheduler(meta: dict[str, Any], fail) -> dict[str, Any]:
    sched = meta["scheduler"]
    if not isinstance(sched, dict):
        raise fail("scheduler", f"is a JSON {type(sched).__name__}, not an object")
    n = sched.get("num_train_timesteps")
    if not _integer(n) or not 1 <= n <= MAX_TRAIN_TIMESTEPS:
        raise fail(
            "scheduler.num_train_timesteps", f"is {n!r}; expected an int in [1, {MAX_TRAIN_TIMESTEPS}]"
        )
    if sched.get("prediction_type", "epsilon") not in ("epsilon", "sample"):
        raise fail(
            "scheduler.prediction_type", f"is {sched['prediction_type']!r}; expected 'epsilon' or 'sample'"
        )
    if not isinstance(sched.get("clip_sample", True), bool):
        raise fail("scheduler.clip_sample", f"is {sched['clip_sample']!r}; expected true or false")
    return sched


def _check_schedule_builds(sched: dict[str, Any], sampler: str, fail) -> None:
    from diffusers import DDIMScheduler, DDPMScheduler

    for cls in {DDPMScheduler, DDIMScheduler if sampler == "ddim" else DDPMScheduler}:
        try:
            cls(**sched)
        except (TypeError, ValueError, NotImplementedError) as e:
            key = "scheduler.beta_schedule" if isinstance(e, NotImplementedError) else "scheduler"
            raise fail(key, f"is not a schedule diffusers' {cls.__name__} builds ({e})") from e


def _tasks(tasks: Any, keys: list[str], cfg: ActionExpertConfig, fail) -> tuple[TaskSpec, ...]:
    if tasks is None:
        return ()
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, dict) for t in tasks):
        raise fail("tasks", f"is {tasks!r}; expected a non-empty list of task objects or null")
    out = []
    for i, t in enumerate(tasks):
        name = t.get("name")
        if not isinstance(name, str) or not name:
            raise fail(f"tasks[{i}].name", f"is {name!r}; expected a non-empty string")

        def task_fail(key: str, problem: str, i=i) -> CheckpointError:
            return fail(f"tasks[{i}].{key.removeprefix('tasks.')}", problem)

        norm = _normalization(t.get("normalization"), keys, cfg, task_fail, padded=True)
        prompts = t.get("task_prompts") or []
        if not isinstance(prompts, list | tuple) or not all(isinstance(x, str) for x in prompts):
            raise fail(f"tasks[{i}].task_prompts", f"is {prompts!r}; expected a list of strings")
        known = {f.name for f in dataclasses.fields(TaskSpec)}
        out.append(TaskSpec(**{**{k: copy.deepcopy(v) for k, v in t.items() if k in known},
                               "normalization": copy.deepcopy(norm), "task_prompts": tuple(prompts)}))  # fmt: skip
    names = [t.name for t in out]
    if len(set(names)) < len(names):
        raise fail("tasks", f"names the tasks {names}: each needs its own name")
    return tuple(out)


def _normalization(
    norm: Any, keys: list[str], cfg: ActionExpertConfig, fail, padded: bool = False
) -> dict[str, Any]:
    if not isinstance(norm, dict):
        raise fail("normalization", f"is a JSON {type(norm).__name__}, not an object")
    widths = {}
    for key in (*keys, "actions"):
        st = norm.get(key)
        if not isinstance(st, dict):
            raise fail(
                f"normalization.{key}", f"is {st!r}; expected the statistics {{min: [...], max: [...]}}"
            )
        for part in ("min", "max"):
            v = st.get(part)
            if not isinstance(v, list) or not v or not all(
                isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x) for x in v
            ):  # fmt: skip
                raise fail(f"normalization.{key}.{part}", "is not a non-empty list of finite numbers")
        if len(st["min"]) != len(st["max"]):
            raise fail(f"normalization.{key}", f"has {len(st['min'])} min but {len(st['max'])} max values")
        widths[key] = len(st["min"])
    state_width = sum(widths[x] for x in keys)
    # a multitask policy's narrower tasks are padded to the expert's widths
    if state_width != cfg.state_dim and not (padded and state_width < cfg.state_dim):
        raise fail("normalization", f"gives the state keys {keys} {state_width} values in all but action_expert.state_dim is {cfg.state_dim}")  # fmt: skip
    if widths["actions"] != cfg.action_dim and not (padded and widths["actions"] < cfg.action_dim):
        raise fail("normalization.actions", f"has {widths['actions']} values but action_expert.action_dim is {cfg.action_dim}")  # fmt: skip
    return norm


def _backbone(ref: Any, fail) -> BackboneRef | None:
    if ref is None:
        return None
    if not isinstance(ref, dict) or not isinstance(ref.get("path"), str | type(None)):
        raise fail("backbone", f"is {ref!r}; expected {{path: ..., trained_hash: ...}} or null")
    known = {f.name for f in dataclasses.fields(BackboneRef)}
    for key in ("trained_hash", "base_hash", "stage"):
        if ref.get(key) is not None and not isinstance(ref[key], str):
            raise fail(f"backbone.{key}", f"is {ref[key]!r}; expected a string or null")
    return BackboneRef(**{k: v for k, v in ref.items() if (k in known and v is not None) or k == "path"})
