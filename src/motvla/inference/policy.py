"""``Policy``: MoTVLA's inference loop (Algorithm 1), one interface for rollouts, servers and tests.

Two modes, as in the paper: given a general prompt, :meth:`Policy.dialogue` answers through the
generalist's slow reasoning and no action is taken; given a task prompt (:meth:`Policy.reset`),
:meth:`Policy.act` runs the action mode: it keeps sliding windows of the last ``H_I`` frames and
robot states, reasons fast on the current frame (every ``reason_every`` steps) to get h^DE, denoises
an action chunk with the action expert (EMA weights; DDIM or DDPM) and executes its first
``n_action_steps`` actions before planning the next chunk.

Observations are dicts with ``state`` (the robot state vector as recorded in the demos), optionally
``privileged`` (the simulator state) and ``rgb`` ((H, W, 3) uint8, the demo camera's view).

Every input is checked where it enters and every output before it leaves (serve, act and evaluate all go through
:meth:`Policy.act`): a state key with NaN / inf after the cast to float32 (a float64 ``1e300`` becomes inf) is a
:class:`NonFiniteError`, one outside its training statistics' range by more than :data:`STATE_MARGIN` ranges
(of at least :data:`STATE_RANGE_FLOOR`) a :class:`StateOutOfRangeError`, and a NaN / inf in h^DE or in the planned
actions a :class:`NonFiniteError`: never returned to a robot. Both are ``ValueError`` s, which the server names to
its client and the CLI prints on one line.
"""

from __future__ import annotations

import copy
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motvla.core.errors import CheckpointError, ConfigError, DataError, MissingPathError
from motvla.data.stats import Normalizer
from motvla.inference.backbones import exported_backbone, load_backbone
from motvla.inference.placement import Placement, placement
from motvla.inference.spec import BackboneRef, PolicySpec, TaskSpec
from motvla.model.action_expert import ActionExpert
from motvla.model.diffusion import denoise, sample_scheduler

STATE_MARGIN = 3.0
"""How far outside its training range a state value may be, in ranges: each dimension of a state key is accepted in
``[min - k * r, max + k * r]``, ``k = STATE_MARGIN`` and ``r = max(max - min, STATE_RANGE_FLOOR)`` from the training
statistics. The bound refuses what is not a state of this robot in these units (1e30; a position in mm where the
policy was trained in m, 1000x; another state vector), not what a closed loop reaches: a rollout leaves the demos'
range (a policy's own actions give poses and speeds the smooth planned demos never show), and the bound sits far
above that. Measured with ``motvla evaluate`` over 100 unseen PickCube-v1 seeds of a diffusion policy trained here
(stages/ae_dp_privileged_dp.yaml on 54 motion-planned demos, 4,000 steps, 80% success_once): no dimension of the
robot or privileged state went further than 0.20 ``r`` past its demos' range, so k = 3 is 15 times that, and it
refused nothing."""

STATE_RANGE_FLOOR = 1.0
"""The least range ``r`` of :data:`STATE_MARGIN`, in the state's own units (m, rad, m/s, a quaternion component): a
dimension the demos hardly move can move over its whole physical extent in a closed loop. In that evaluation the
cube's orientation (a quaternion component, privileged[34]) spans [-0.023, 0.0086] in the demos, which lift the cube
upright, and reached 0.206 when a rollout turned the cube: 6.3 of its own ranges outside, which a bare multiple of
the range refused (k = 3 without the floor refused seed 1000098), and 0.20 of this floor. One unit admits a whole
quaternion or a radian of joint travel past a narrow range and still refuses the unit errors and garbage above."""


class NonFiniteError(DataError):
    """A NaN or inf in an observation (after the cast to the model's dtype) or in what the policy computed from one
    (h^DE, the action chunk): refused by name, never acted on or returned."""


class StateOutOfRangeError(DataError):
    """A state value farther than :data:`STATE_MARGIN` ranges outside its training statistics: not a state of the
    robot (or not in the units) the policy was trained on."""


def _where(bad: np.ndarray) -> str:
    shown = ", ".join(str(int(i)) for i in bad[:5])
    return f"index {shown}" + (f" (and {bad.size - 5} more)" if bad.size > 5 else "")


def check_finite(x: np.ndarray, what: str, fix: str) -> np.ndarray:
    """``x`` unchanged, or :class:`NonFiniteError` naming ``what``, the first bad indices and values, and ``fix``."""
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        flat = x.reshape(-1)
        raise NonFiniteError(
            f"{what} holds {bad.size} non-finite value(s) at {_where(bad)} ({', '.join(str(flat[i]) for i in bad[:3])}); "
            + fix
        )
    return x


class Policy:
    """A trained stage-2 policy acting in closed loop: the action expert (EMA weights), the frozen stage-1 backbone
    it reasons with (unless ``spec.hde == 'none'``), and its :class:`~motvla.inference.spec.PolicySpec` (statistics,
    schedule, task, chunk execution). Build one with :meth:`from_checkpoint` (a stage-2 checkpoint or an exported
    directory) or :meth:`from_spec`."""

    def __init__(self, expert: ActionExpert, spec: PolicySpec, backbone=None, *, seed: int = 0) -> None:
        """
        Args:
            expert: the action expert (EMA weights), in eval mode; its config is ``spec.action_expert``.
            spec: what the policy is (:class:`~motvla.inference.spec.PolicySpec`).
            backbone: the frozen stage-1 MoTVLA (needed unless ``spec.hde == 'none'``).
            seed: the sampler's noise generator seed at :meth:`reset`.
        """
        c = expert.config
        if c.to_dict() != spec.action_expert.to_dict():
            raise ConfigError(
                "the expert's config is not the spec's action_expert: build it from spec.action_expert"
            )
        spec.check_execution()
        if spec.reasons and backbone is None:
            raise ConfigError("this policy reasons with the stage-1 backbone (h^DE) but none was given")
        torch.set_flush_denormal(True)  # denormals slow CPU matmuls several-fold (see ActionExpertDP.setup)
        self.spec = spec
        self.expert = expert.eval()
        self.backbone = backbone
        self._set_task(spec.task())
        self.scheduler = sample_scheduler(spec.scheduler, spec.sampler, spec.num_inference_steps)
        self.reason_every = spec.reason_every or spec.n_action_steps
        self.seed = seed
        first = next(expert.parameters())
        self.device, self.dtype = first.device, first.dtype  # where and in what the expert was placed
        self.timings: dict[str, list[float]] = {"reason": [], "denoise": []}
        self.reset()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, backbone_ckpt: str | None = None, *, device: str | None = None,
        dtype: str | None = None, **overrides: Any,
    ) -> Policy:  # fmt: skip
        """A policy from a stage-2 checkpoint (EMA weights); the backbone is loaded from the recorded stage-1
        checkpoint (or ``backbone_ckpt``). ``device`` / ``dtype``: where and in what it acts
        (:func:`motvla.inference.placement.placement`: ``auto``, ``cuda:0``, ``bf16``, ...); neither given: the
        CPU in fp32."""
        place = _placement(device, dtype)
        from motvla.inference.checkpoints import read_checkpoint

        p = Path(path)
        if not p.exists():
            raise MissingPathError(
                f"no stage-2 checkpoint at {p}; train one with `motvla fit --config stages/ae_dp.yaml`"
            )
        from motvla.inference.export import POLICY_CONFIG, read_policy_dir

        # a `motvla export` directory: no Lightning checkpoint, the backbone inside
        if (p / POLICY_CONFIG).is_file():
            meta = read_policy_dir(p)  # policy.json and the weights' header checked before anything is built
            seed = overrides.pop("seed", None)
            spec = PolicySpec.from_dict(meta, str(p / POLICY_CONFIG)).replace(**overrides)
            backbone = None
            if spec.reasons and backbone_ckpt is None:
                backbone = exported_backbone(p / spec.backbone.path, spec.backbone.trained_hash, place)
            return cls.from_spec(spec, meta["ema_state_dict"], backbone=backbone, backbone_ckpt=backbone_ckpt,
                                 seed=seed or 0, place=place)  # fmt: skip
        # a sharded directory (DeepSpeed, FSDP2) holds the whole EMA weights in its checkpoint dict
        ckpt = read_checkpoint(p, weights=False)
        meta = ckpt.get("motvla")
        if not isinstance(meta, dict) or meta.get("stage") != "ae_dp":
            raise CheckpointError(
                f"{p} is not a stage-2 (ae_dp) checkpoint; pass one written by `motvla fit --config stages/ae_dp.yaml`"
            )
        return cls.from_meta(
            meta, backbone_ckpt=backbone_ckpt, where=f"{p} (its 'motvla' section)", place=place, **overrides
        )

    @classmethod
    def build(cls, expert: ActionExpert, backbone=None, *, seed: int = 0, **spec: Any) -> Policy:
        """A policy from an expert and the fields of its spec (``scheduler``, ``normalization``, ``state_keys``,
        ``hde``, ...; ``action_expert`` is the expert's config), checked as a file's are
        (:meth:`PolicySpec.from_dict`): for policies made in code (tests, benchmarks, a random preset)."""
        d = {"action_expert": expert.config.to_dict(), **spec}
        return cls(expert, PolicySpec.from_dict(d, "Policy.build's spec"), backbone, seed=seed)

    @classmethod
    def from_meta(
        cls, meta: dict[str, Any], backbone=None, backbone_ckpt: str | None = None, where: str = "the checkpoint",
        place: Placement | None = None, **overrides: Any,
    ) -> Policy:  # fmt: skip
        """A policy from a checkpoint's ``motvla`` section (its spec and ``ema_state_dict``); ``overrides``: spec
        fields to change (None: keep), e.g. ``n_action_steps``; ``place``: as :meth:`from_spec`."""
        seed = overrides.pop("seed", None)
        spec = PolicySpec.from_dict(meta, where).replace(**overrides)
        return cls.from_spec(spec, meta["ema_state_dict"], backbone=backbone, backbone_ckpt=backbone_ckpt,
                             seed=seed or 0, place=place)  # fmt: skip

    @classmethod
    def from_spec(cls, spec: PolicySpec, weights: dict[str, torch.Tensor], backbone=None,
                  backbone_ckpt: str | None = None, seed: int = 0, place: Placement | None = None) -> Policy:  # fmt: skip
        """A policy from its spec and the action expert's weights; the backbone is loaded from the spec's reference
        (or ``backbone_ckpt``) unless given. ``place``: the device and dtype of the expert and of a backbone
        loaded here (a given backbone stays where it is: the rollout callback shares the training module's);
        default the CPU in fp32."""
        from motvla.model.action_expert import check_weights_match

        config = spec.action_expert
        # the sizes the config declares are compared with the weights' on the meta device before the real build
        check_weights_match(config, {k: tuple(v.shape) for k, v in weights.items()},
                            "the checkpoint's action_expert config and its EMA weights")  # fmt: skip
        expert = ActionExpert(config)
        missing, unexpected = expert.load_state_dict(weights, strict=False)
        if missing or unexpected:
            raise CheckpointError(
                f"the checkpoint's action expert does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        if spec.reasons and backbone is None:
            ref = backbone_ckpt or (spec.backbone.path if spec.backbone is not None else None)
            if ref is None:
                raise CheckpointError("the checkpoint records no stage-1 backbone; pass backbone_ckpt")
            recorded = spec.backbone or BackboneRef(path=ref)
            backbone = load_backbone(ref, recorded.trained_hash, recorded.stage, place)
        if place is not None:
            expert = place.place(expert)
        return cls(expert.eval(), spec, backbone, seed=seed)

    @classmethod
    def from_module(
        cls, module, weights: dict[str, Any] | None = None, place: Placement | None = None, **overrides: Any
    ) -> Policy:
        """A policy from a live :class:`motvla.train.ae_dp.ActionExpertDP` (EMA weights; used by the rollout
        callback). ``weights``: the module's :meth:`~motvla.train.ae_dp.ActionExpertDP.ema_weights`, gathered by
        every process when the expert is sharded (this then runs on one process only). ``place``: where the
        policy acts (the callback: the module's device, the run's precision); the module's own backbone is shared
        as it is, a sharded one is reloaded whole onto ``place``."""
        from motvla.model.ema import is_sharded

        weights = weights if weights is not None else module.ema_weights()
        meta = {**module.meta, "ema_state_dict": weights}
        backbone = module.backbone
        # a backbone partitioned over the processes is reloaded whole from its checkpoint
        if backbone is not None and is_sharded(backbone):
            backbone = None
        return cls.from_meta(meta, backbone=backbone, place=place, **overrides)

    def fork(self) -> Policy:
        """A policy sharing this one's model (expert, backbone, statistics, settings) with its own episode state
        (windows, action queue, generator, timings), started with the canonical prompt: one per client of a server."""
        p = copy.copy(self)
        p.timings = {"reason": [], "denoise": []}
        p.reset()
        return p

    # ------------------------------------------------------------------ action mode

    def _set_task(self, task: TaskSpec) -> None:
        """Acts for ``task``: its statistics scale the observations and actions (its state padded to the expert's
        width, its actions the first ``task.action_dim`` of the expert's)."""
        self.task = task
        keys = self.spec.state_keys
        self.state_norm = {k: Normalizer(task.normalization[k]) for k in keys}
        self.state_bounds = {k: accepted_range(task.normalization[k]) for k in keys}
        self.action_norm = Normalizer(task.normalization["actions"])

    def reset(self, task_prompt: str | None = None, seed: int | None = None, task: str | None = None) -> None:
        """Starts an episode: empties the windows and the action queue. ``task_prompt`` defaults to the task's
        canonical one. A multitask policy acts for the task named by ``task``, else the one whose prompts hold
        ``task_prompt``, else its first (:meth:`~motvla.inference.spec.PolicySpec.task`)."""
        if self.spec.tasks or task is not None:
            self._set_task(self.spec.task(task, task_prompt))
        prompts = self.task.task_prompts
        if task_prompt is None and self.spec.reasons and not prompts:
            raise ConfigError("no task prompt: pass reset(task_prompt=...)")
        self.task_prompt = task_prompt or (prompts[0] if prompts else "")
        self.states: deque = deque(maxlen=self.expert.config.obs_horizon)
        self.frames: deque = deque(maxlen=self.expert.config.obs_horizon)
        self.queue: deque = deque()
        self.t = 0
        self.last_reason_t: int | None = None
        self.hde_cache: tuple[torch.Tensor, torch.Tensor] | None = None
        self.reasoning: str | None = None
        self.last_chunk: np.ndarray | None = None
        self.choices: list[np.ndarray] = []
        """With a target token (``target_parts``): each plan's weights on the candidates, what the words were taken to name."""
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed if seed is None else seed)

    def needs_image(self) -> bool:
        """Whether the next :meth:`act` call needs ``obs['rgb']`` (image windows, or fast reasoning due)."""
        return self.expert.config.use_images or (not self.queue and self._reason_due())

    def _reason_due(self) -> bool:
        return self.spec.reasons and (
            self.last_reason_t is None or self.t - self.last_reason_t >= self.reason_every
        )

    def _state(self, obs: dict[str, Any]) -> np.ndarray:
        parts = []
        for k in self.spec.state_keys:
            if obs.get(k) is None:
                raise DataError(
                    f"the observation has no {k!r} (the policy's state_keys are {self.spec.state_keys})"
                )
            x = _as_float32(obs[k], f"observation {k!r}")
            y = self.state_norm[k].normalize(x, f"observation {k}")  # the width is checked here first
            lo, hi = self.state_bounds[k]
            out = np.flatnonzero((x < lo) | (x > hi))
            if out.size:
                st, i = self.state_norm[k].stats, int(out[0])
                raise StateOutOfRangeError(
                    f"observation {k!r} is outside the range the policy accepts at {_where(out)}: {k}[{i}] = {x[i]:.6g}, "
                    f"accepted [{lo[i]:.6g}, {hi[i]:.6g}] (the training data's [{st['min'][i]:.6g}, {st['max'][i]:.6g}] "
                    f"widened by {STATE_MARGIN:g} ranges, of at least {STATE_RANGE_FLOOR:g}, each side). It is not a "
                    "state of the robot, units and state layout the policy was trained on: check what is sent as "
                    f"{k!r} (units, order, the state keys {self.spec.state_keys})."
                )
            parts.append(y)
        state = np.concatenate(parts)
        width = self.expert.config.state_dim  # a narrower task of a multitask policy: zeros after its own
        return (
            state
            if len(state) == width
            else np.concatenate([state, np.zeros(width - len(state), state.dtype)])
        )

    def _check_rgb(self, rgb) -> np.ndarray:
        rgb = np.asarray(rgb)
        s = self.expert.config.image_size
        want = (s, s, 3) if self.expert.config.use_images else None
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3 or (want and rgb.shape != want):
            raise DataError(
                f"obs['rgb'] must be a ({s}, {s}, 3) uint8 image (the demos' camera), got {rgb.shape} {rgb.dtype}"
            )
        return rgb

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """One environment step: the next action (D_a,) in the environment's units."""
        state = self._state(obs)
        raw = obs.get("state")
        robot_state = None if raw is None else _as_float32(raw, "observation 'state'").reshape(1, -1)
        rgb = obs.get("rgb")
        if rgb is not None:
            rgb = self._check_rgb(rgb)
        elif self.needs_image():
            raise DataError(
                "this step needs obs['rgb'] (image window or fast reasoning); see Policy.needs_image()"
            )
        if not self.states:  # the episode start: the window is padded with the first observation
            for _ in range(self.states.maxlen):
                self.states.append(state)
                self.frames.append(rgb)
        else:
            self.states.append(state)
            self.frames.append(rgb)
        if not self.queue:
            for a in self._plan(rgb, robot_state):
                self.queue.append(a)
        self.t += 1
        return self.queue.popleft()

    def _plan(self, rgb, robot_state: np.ndarray | None) -> np.ndarray:
        c = self.expert.config
        dev = self.device
        hde = hde_mask = None
        if self.spec.reasons:
            if self._reason_due():
                t0 = time.perf_counter()
                hde, hde_mask, text = self.reason(rgb, robot_state)
                self.timings["reason"].append(time.perf_counter() - t0)
                self.hde_cache, self.reasoning, self.last_reason_t = (hde, hde_mask), text, self.t
            hde, hde_mask = self.hde_cache
            if not torch.isfinite(hde).all():
                check_finite(hde.float().cpu().numpy(), "h^DE (the backbone's fast reasoning on this frame)",
                             "the stage-1 backbone's weights or this frame make it diverge; no action was taken.")  # fmt: skip
        t0 = time.perf_counter()
        state = torch.from_numpy(np.stack(self.states))[None].to(dev)
        frames = torch.from_numpy(np.stack(self.frames))[None].to(dev) if c.use_images else None
        cond, cond_mask = self.expert.encode_condition(state, frames, hde, hde_mask)
        if c.target_parts:
            self.choices.append(self.expert.last_choice[0].float().cpu().numpy())  # set by encode_condition
        chunk = denoise(self.expert, self.scheduler, cond, cond_mask, self.generator)[0].float().cpu().numpy()
        chunk = chunk[:, : self.task.action_dim]  # a narrower task's own dimensions (the rest were padding)
        self.timings["denoise"].append(time.perf_counter() - t0)
        fix = "no action was taken. The action expert's weights hold NaN / inf, or it diverged on this observation."
        check_finite(chunk, "the denoised action chunk", fix)
        actions = check_finite(
            self.action_norm.unnormalize(chunk, "predicted actions"), "the action chunk", fix
        )
        self.last_chunk = actions  # the whole (H_A, D_a) chunk; the first n_action_steps are executed
        return actions[: self.spec.n_action_steps]

    def reason(self, rgb, robot_state: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor, str]:
        """Fast reasoning on one frame (H, W, 3) uint8 with the episode's task prompt: h^DE (1, Q, D), its mask
        (1, Q) and the decoded motion step. ``robot_state``: the raw robot state (1, D_s) for a backbone with a
        state token."""
        if self.backbone is None:
            raise ConfigError("this policy has no stage-1 backbone (hde='none'): it does not reason")
        from motvla.inference.frames import generalist_features, reason_on_frames

        if (
            self.spec.conditioning == "generalist"
        ):  # the generalist-only baseline: no domain expert, no motion step
            h, m = generalist_features(self.backbone, rgb[None], [self.task_prompt])
            return h.to(self.device), m.to(self.device), ""
        out = reason_on_frames(self.backbone, rgb[None], [self.task_prompt], robot_state)
        return out.hidden.to(self.device), out.mask.to(self.device), out.text[0]

    # ------------------------------------------------------------------ dialogue mode

    def dialogue(self, prompt: str, image=None, max_new_tokens: int = 64) -> str:
        """Slow reasoning by the generalist (Algorithm 1's dialogue mode); no action is taken."""
        if self.backbone is None:
            raise ConfigError("dialogue needs the stage-1 backbone")
        images = None
        if image is not None:
            from motvla.inference.frames import resize_frames

            images = resize_frames(np.asarray(image)[None], self.backbone.config.vision.image_size)
        return self.backbone.slow_reason(prompt, images=images, max_new_tokens=max_new_tokens).text[0]


def _placement(device: str | None, dtype: str | None) -> Placement | None:
    """The placement ``device`` / ``dtype`` name; None (the CPU in fp32) when neither is given."""
    if device is None and dtype is None:
        return None
    return placement(device or "auto", dtype or "auto")


def accepted_range(stats: dict[str, list[float]]) -> tuple[np.ndarray, np.ndarray]:
    """Per dimension, the ``[lo, hi]`` a state value must lie in (:data:`STATE_MARGIN`, :data:`STATE_RANGE_FLOOR`)."""
    lo, hi = np.asarray(stats["min"], np.float64), np.asarray(stats["max"], np.float64)
    r = np.maximum(hi - lo, STATE_RANGE_FLOOR)
    return lo - STATE_MARGIN * r, hi + STATE_MARGIN * r


def _as_float32(value: Any, what: str) -> np.ndarray:
    """``value`` as a flat float32 vector, refused (:class:`NonFiniteError`) if it holds NaN / inf after the cast:
    the model computes in float32 (or bf16, whose range is float32's), so a float64 1e300 is inf to it."""
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            x = np.asarray(value, dtype=np.float32).reshape(-1)
    except (TypeError, ValueError) as e:
        raise DataError(f"{what} is not a vector of numbers ({e})") from e
    return check_finite(x, what, "send finite numbers (a float64 value beyond float32's 3.4e38 becomes inf).")
