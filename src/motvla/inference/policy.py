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

from motvla.core.errors import DataError
from motvla.data.stats import Normalizer
from motvla.model.action_expert import ActionExpert, ActionExpertConfig
from motvla.model.diffusion import Sampler, denoise, sample_scheduler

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
    def __init__(
        self,
        expert: ActionExpert,
        *,
        scheduler_config: dict[str, Any],
        normalization: dict[str, dict[str, list[float]]],
        state_keys: list[str],
        backbone=None,
        hde: str = "online",
        conditioning: str = "domain_expert",
        task_prompts: list[str] | None = None,
        control_mode: str | None = None,
        env_id: str | None = None,
        image_size: int | None = None,
        camera: dict | str | None = "unrecorded",
        scene: dict | None = None,
        extra_layout: dict | None = None,
        sampler: Sampler = "ddim",
        num_inference_steps: int = 10,
        n_action_steps: int = 8,
        reason_every: int | None = None,
        seed: int = 0,
    ) -> None:
        """
        Args:
            expert: the action expert (EMA weights), in eval mode.
            normalization: per-key statistics (``state_keys`` + ``actions``) from the training data.
            backbone: the frozen stage-1 MoTVLA (needed unless ``hde == 'none'``).
            conditioning: what the expert was conditioned on (the feature cache's): ``domain_expert`` (h^DE) or
                ``generalist`` (the generalist-only baseline: the hidden states of a stage-0 backbone's generalist).
            n_action_steps: actions executed per denoised chunk (<= the action horizon).
            reason_every: environment steps between fast-reasoning calls (default: once per chunk).
            camera: the demo camera of the training frames (the episode manifest's ``camera``; None: the
                env's own); rollouts refuse a task whose demo camera is now another.
            scene: the training demos' added objects (the manifest's ``scene``, :func:`motvla.sim.envs.scene_record`;
                None: the task's own scene); rollouts build the same scene.
            extra_layout: the layout of the image-mode extra the policy reads (``state_keys`` with ``extra``);
                rollouts refuse an environment whose extra is laid out otherwise.
        """
        c = expert.config
        if not 1 <= n_action_steps <= c.action_horizon:
            raise ValueError(
                f"n_action_steps must be in [1, {c.action_horizon}] (the action horizon), got {n_action_steps}"
            )
        if hde != "none" and backbone is None:
            raise ValueError("this policy reasons with the stage-1 backbone (h^DE) but none was given")
        torch.set_flush_denormal(True)  # denormals slow CPU matmuls several-fold (see ActionExpertDP.setup)
        self.expert = expert.eval()
        self.backbone = backbone
        self.hde = hde
        self.conditioning = conditioning
        self.state_keys = list(state_keys)
        self.state_norm = {k: Normalizer(normalization[k]) for k in self.state_keys}
        self.state_bounds = {k: accepted_range(normalization[k]) for k in self.state_keys}
        self.action_norm = Normalizer(normalization["actions"])
        self.scheduler_config = scheduler_config
        self.sampler = sampler
        self.num_inference_steps = num_inference_steps
        self.scheduler = sample_scheduler(scheduler_config, sampler, num_inference_steps)
        self.n_action_steps = n_action_steps
        self.reason_every = reason_every or n_action_steps
        self.task_prompts = list(task_prompts or [])
        self.control_mode = control_mode
        self.env_id = env_id
        self.image_size = image_size
        self.camera = camera
        self.scene = scene
        self.extra_layout = extra_layout
        self.seed = seed
        self.device = next(expert.parameters()).device
        self.timings: dict[str, list[float]] = {"reason": [], "denoise": []}
        self.reset()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_checkpoint(cls, path: str | Path, backbone_ckpt: str | None = None, **overrides: Any) -> Policy:
        """A policy from a stage-2 checkpoint (EMA weights); the backbone is loaded from the recorded stage-1
        checkpoint (or ``backbone_ckpt``)."""
        from motvla.inference.checkpoints import read_checkpoint

        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(
                f"no stage-2 checkpoint at {p}; train one with `motvla fit --config stages/ae_dp.yaml`"
            )
        from motvla.inference.export import POLICY_CONFIG, check_policy_meta, read_policy_dir

        # a `motvla export` directory: no Lightning checkpoint, the backbone inside
        if (p / POLICY_CONFIG).is_file():
            meta = read_policy_dir(p)  # policy.json and the weights' header checked before anything is built
            backbone = None
            if meta["hde"] != "none" and backbone_ckpt is None:
                backbone = _exported_backbone(
                    p / meta["backbone"]["path"], meta["backbone"].get("trained_hash")
                )
            return cls.from_meta(meta, backbone=backbone, backbone_ckpt=backbone_ckpt, **overrides)
        # a sharded directory (DeepSpeed, FSDP2) holds the whole EMA weights in its checkpoint dict
        ckpt = read_checkpoint(p, weights=False)
        meta = ckpt.get("motvla")
        if not isinstance(meta, dict) or meta.get("stage") != "ae_dp":
            raise ValueError(
                f"{p} is not a stage-2 (ae_dp) checkpoint; pass one written by `motvla fit --config stages/ae_dp.yaml`"
            )
        check_policy_meta(meta, f"{p} (its 'motvla' section)")
        return cls.from_meta(meta, backbone_ckpt=backbone_ckpt, **overrides)

    @classmethod
    def from_meta(
        cls, meta: dict[str, Any], backbone=None, backbone_ckpt: str | None = None, **overrides: Any
    ) -> Policy:
        from motvla.model.action_expert import check_weights_match

        config = ActionExpertConfig.from_dict(meta["action_expert"])
        weights = meta["ema_state_dict"]
        # the sizes the config declares are compared with the weights' on the meta device before the real build
        check_weights_match(config, {k: tuple(v.shape) for k, v in weights.items()},
                            "the checkpoint's action_expert config and its EMA weights")  # fmt: skip
        expert = ActionExpert(config)
        missing, unexpected = expert.load_state_dict(meta["ema_state_dict"], strict=False)
        if missing or unexpected:
            raise ValueError(
                f"the checkpoint's action expert does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        if meta["hde"] != "none" and backbone is None:
            ref = backbone_ckpt or (meta.get("backbone") or {}).get("path")
            if ref is None:
                raise ValueError("the checkpoint records no stage-1 backbone; pass backbone_ckpt")
            recorded = meta.get("backbone") or {}
            backbone = _load_backbone(ref, recorded.get("trained_hash"), recorded.get("stage", "de_sft"))
        kw = dict(
            scheduler_config=meta["scheduler"],
            normalization=meta["normalization"],
            state_keys=meta["state_keys"],
            backbone=backbone,
            hde=meta["hde"],
            conditioning=meta.get("conditioning", "domain_expert"),
            task_prompts=meta.get("task_prompts"),
            control_mode=meta.get("control_mode"),
            env_id=meta.get("env_id"),
            image_size=meta.get("image_size"),
            camera=meta.get("camera", "unrecorded"),
            scene=meta.get("scene"),
            extra_layout=meta.get("extra_layout"),
            sampler=meta.get("sampler", "ddim"),
            num_inference_steps=meta.get("num_inference_steps", 10),
            n_action_steps=meta.get("n_action_steps", 8),  # recorded by export.save_policy
            reason_every=meta.get("reason_every"),
        )
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(expert.eval(), **kw)

    @classmethod
    def from_module(cls, module, weights: dict[str, Any] | None = None, **overrides: Any) -> Policy:
        """A policy from a live :class:`motvla.train.ae_dp.ActionExpertDP` (EMA weights; used by the rollout
        callback). ``weights``: the module's :meth:`~motvla.train.ae_dp.ActionExpertDP.ema_weights`, gathered by
        every process when the expert is sharded (this then runs on one process only)."""
        from motvla.model.ema import is_sharded

        weights = weights if weights is not None else module.ema_weights()
        meta = {**module.meta, "ema_state_dict": weights}
        backbone = module.backbone
        # a backbone partitioned over the processes is reloaded whole from its checkpoint
        if backbone is not None and is_sharded(backbone):
            backbone = None
        return cls.from_meta(meta, backbone=backbone, **overrides)

    def fork(self) -> Policy:
        """A policy sharing this one's model (expert, backbone, statistics, settings) with its own episode state
        (windows, action queue, generator, timings), started with the canonical prompt: one per client of a server."""
        p = copy.copy(self)
        p.timings = {"reason": [], "denoise": []}
        p.reset()
        return p

    # ------------------------------------------------------------------ action mode

    def reset(self, task_prompt: str | None = None, seed: int | None = None) -> None:
        """Starts an episode: empties the windows and the action queue; ``task_prompt`` defaults to the canonical one."""
        if task_prompt is None and self.hde != "none" and not self.task_prompts:
            raise ValueError("no task prompt: pass reset(task_prompt=...)")
        self.task_prompt = task_prompt or (self.task_prompts[0] if self.task_prompts else "")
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
        return self.hde != "none" and (
            self.last_reason_t is None or self.t - self.last_reason_t >= self.reason_every
        )

    def _state(self, obs: dict[str, Any]) -> np.ndarray:
        parts = []
        for k in self.state_keys:
            if obs.get(k) is None:
                raise ValueError(
                    f"the observation has no {k!r} (the policy's state_keys are {self.state_keys})"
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
                    f"{k!r} (units, order, the state keys {self.state_keys})."
                )
            parts.append(y)
        return np.concatenate(parts)

    def _check_rgb(self, rgb) -> np.ndarray:
        rgb = np.asarray(rgb)
        s = self.expert.config.image_size
        want = (s, s, 3) if self.expert.config.use_images else None
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3 or (want and rgb.shape != want):
            raise ValueError(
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
            raise ValueError(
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
        if self.hde != "none":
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
        self.timings["denoise"].append(time.perf_counter() - t0)
        fix = "no action was taken. The action expert's weights hold NaN / inf, or it diverged on this observation."
        check_finite(chunk, "the denoised action chunk", fix)
        actions = check_finite(
            self.action_norm.unnormalize(chunk, "predicted actions"), "the action chunk", fix
        )
        self.last_chunk = actions  # the whole (H_A, D_a) chunk; the first n_action_steps are executed
        return actions[: self.n_action_steps]

    def reason(self, rgb, robot_state: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor, str]:
        """Fast reasoning on one frame (H, W, 3) uint8 with the episode's task prompt: h^DE (1, Q, D), its mask
        (1, Q) and the decoded motion step. ``robot_state``: the raw robot state (1, D_s) for a backbone with a
        state token."""
        if self.backbone is None:
            raise ValueError("this policy has no stage-1 backbone (hde='none'): it does not reason")
        from motvla.inference.frames import generalist_features, reason_on_frames

        if (
            self.conditioning == "generalist"
        ):  # the generalist-only baseline: no domain expert, no motion step
            h, m = generalist_features(self.backbone, rgb[None], [self.task_prompt])
            return h.to(self.device), m.to(self.device), ""
        out = reason_on_frames(self.backbone, rgb[None], [self.task_prompt], robot_state)
        return out.hidden.to(self.device), out.mask.to(self.device), out.text[0]

    # ------------------------------------------------------------------ dialogue mode

    def dialogue(self, prompt: str, image=None, max_new_tokens: int = 64) -> str:
        """Slow reasoning by the generalist (Algorithm 1's dialogue mode); no action is taken."""
        if self.backbone is None:
            raise ValueError("dialogue needs the stage-1 backbone")
        images = None
        if image is not None:
            from motvla.inference.frames import resize_frames

            images = resize_frames(np.asarray(image)[None], self.backbone.config.vision.image_size)
        return self.backbone.slow_reason(prompt, images=images, max_new_tokens=max_new_tokens).text[0]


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
        raise ValueError(f"{what} is not a vector of numbers ({e})") from e
    return check_finite(x, what, "send finite numbers (a float64 value beyond float32's 3.4e38 becomes inf).")


_BACKBONES: dict[tuple[str, str], Any] = {}


def _exported_backbone(path: Path, trained_hash: str | None):
    """The stage-1 backbone an exported policy directory holds, checked against the hash the policy recorded."""
    from motvla.inference.checkpoints import trained_fingerprint
    from motvla.model import MoTVLA, loading

    plan = check_backbone_dir(path)  # what from_pretrained would build, checked against the files first
    model = loading.build(MoTVLA, plan).eval().requires_grad_(False)
    got = trained_fingerprint(model)
    if trained_hash is not None and got != trained_hash:
        raise ValueError(
            f"the exported backbone {path} holds other weights (hash {got[:12]}) than the policy was trained with "
            f"({trained_hash[:12]}); export the policy again."
        )
    return model


def check_backbone_dir(path: Path):
    """Checks an exported policy's backbone directory (``save_pretrained``'s) against its ``model.safetensors``
    headers before anything is built: the layer counts against the layers the weights hold, then every key and
    shape against a build on the meta device (:func:`motvla.model.loading.check_plan`, which ``from_pretrained``
    also runs). A config that does not describe the weights (a huge ``hidden_size``, a value of the wrong type)
    is a :class:`~motvla.model.weights.CheckpointError` naming the file, with nothing allocated. Returns the
    checked :class:`motvla.model.loading.BuildPlan` (what ``from_pretrained`` builds)."""
    import re

    from motvla.model import MoTVLA, loading
    from motvla.model.weights import CheckpointError

    config = Path(path) / "config.json"
    try:
        plan = loading.plan_pretrained(path)  # the config and the files' headers: nothing else is read
        c = plan.config
        counts = [("layers", c.num_hidden_layers, "num_hidden_layers")]
        if c.vision is not None:
            counts.append(
                ("vision.encoder.encoder.layers", c.vision.num_hidden_layers, "vision.num_hidden_layers")
            )
        for prefix, declared, field in counts:
            found = {
                int(m.group(1)) for k in plan.weights if (m := re.match(rf"{re.escape(prefix)}\.(\d+)\.", k))
            }
            if len(found) != declared:
                raise CheckpointError(
                    f"{config}: {field} is {declared!r} but {path}/model.safetensors holds {len(found)} such layers; "
                    "the config does not describe these weights (export the policy again). Nothing was built."
                )
        loading.check_plan(MoTVLA, plan)  # every key and shape, against the headers, on the meta device
    except CheckpointError as e:
        if str(config) in str(e):
            raise
        raise CheckpointError(f"{config} does not describe the weights beside it: {e}") from e
    except FileNotFoundError:
        raise
    except Exception as e:  # only the config file feeds this: whatever it raises, the file is bad
        raise CheckpointError(
            f"{config} is not a backbone config this motvla builds ({type(e).__name__}: {e}); export the policy "
            "again. Nothing was built."
        ) from e
    return plan


def _load_backbone(path: str, trained_hash: str | None, stage: str = "de_sft"):
    from motvla.inference.checkpoints import load_stage1

    if (path, stage) not in _BACKBONES:
        _BACKBONES[(path, stage)] = load_stage1(path, stage=stage)
    model, meta = _BACKBONES[(path, stage)]
    if trained_hash is not None and meta["trained_hash"] != trained_hash:
        raise ValueError(
            f"the stage-1 checkpoint {path} holds other weights (hash {meta['trained_hash'][:12]}) than the backbone "
            f"the policy was trained with ({trained_hash[:12]}); pass the stage-1 checkpoint it was trained on "
            "(backbone_ckpt)."
        )
    return model
