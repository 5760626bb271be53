"""Stage-2 data: episode shards -> observation/action windows, normalised.

A window at frame ``t`` of an episode of ``T`` frames holds the observations of frames
``t - H_I + 1 .. t`` and the actions of frames ``t .. t + H_A - 1``. At the episode start the first
observation is repeated, at the end the last action is repeated (diffusion_policy's padding);
``action_mask`` marks the real actions. Axis legend: ``H_I`` observation horizon, ``H_A`` action
horizon, ``D_s`` / ``D_a`` state / action dims, ``Q`` queries, ``D`` model width::

    rgb           (H_I, H, W, 3) uint8      (when ``use_rgb``)
    state         (H_I, D_s) float32        normalised to [-1, 1]; the ``state_keys`` concatenated
                                            (``state`` = robot, ``privileged`` = full simulator state)
    actions       (H_A, D_a) float32        normalised to [-1, 1]
    action_mask   (H_A,) bool
    frame         (H, W, 3) uint8           the current frame (fast-reasoning input)
    robot_state   (D_s,) float32            the raw robot state at frame t (fast reasoning's state token)
    task_prompt   str                       one of the episode's task prompts
    step_text     str                       the motion step at frame t
    hde, hde_mask (Q, D) float16, (Q,) bool (when ``use_hde``: the cached h^DE of frame t)
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Literal

import lightning as L
import numpy as np

from motvla.core.errors import ConfigError, DataError
from motvla.data.episode_tasks import Task, check_tasks_agree, joint_stats, pad_last, read_task, sources_of
from motvla.data.formats import EPISODE_FORMAT, BadSample, Episode
from motvla.data.pipeline import (
    PAD_KEY,
    BadDataTracker,
    HeldOutShare,
    Loader,
    Mixture,
    Source,
    shard_pipeline,
    trainer_epoch,
)
from motvla.data.shards import shard_counts, shard_urls
from motvla.data.stats import Normalizer


def window_indices(
    T: int, t: int, obs_horizon: int, action_horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(observation frame indices (H_I,), action frame indices (H_A,), action mask (H_A,)) at frame ``t``."""
    obs = np.clip(np.arange(t - obs_horizon + 1, t + 1), 0, T - 1)
    act = np.arange(t, t + action_horizon)
    mask = act < T
    return obs, np.clip(act, 0, T - 1), mask


class WindowCutter:
    """Pipeline stage: episodes -> windows (every frame of every episode is a window start)."""

    def __init__(
        self,
        obs_horizon: int,
        action_horizon: int,
        state_norm: dict[str, Normalizer] | None,
        action_norm: Normalizer | None,
        use_rgb: bool,
        use_hde: bool,
        seed: int = 0,
        state_keys: tuple[str, ...] = ("state",),
        prompt_choice: str = "random",
        aux_keys: tuple[str, ...] = (),
        task: int = 0,
        state_width: int | None = None,
        action_width: int | None = None,
        aux_width: int | None = None,
        robot_width: int | None = None,
    ) -> None:
        self.task = task
        self.state_width, self.action_width, self.aux_width = state_width, action_width, aux_width
        self.robot_width = robot_width
        self.state_keys = tuple(state_keys)
        self.aux_keys = tuple(aux_keys)
        self.prompt_choice = prompt_choice
        self.obs_horizon = obs_horizon
        self.action_horizon = action_horizon
        self.state_norm = state_norm
        self.action_norm = action_norm
        self.use_rgb = use_rgb
        self.use_hde = use_hde
        self.rng = np.random.default_rng(seed)

    def _concat(self, ep: Episode, keys: tuple[str, ...], option: str) -> np.ndarray:
        parts = []
        for k in keys:
            x = getattr(ep, k)
            if x is None:
                raise BadSample(f"{option} asks for {k!r} but episode {ep.key} has none")
            parts.append(self.state_norm[k].normalize(x, f"episode {k}") if self.state_norm else x)
        return np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]

    def __call__(self, episodes: Iterator[Episode]) -> Iterator[dict[str, Any]]:
        for ep in episodes:
            state = self._concat(ep, self.state_keys, "state_keys")
            aux = (
                pad_last(self._concat(ep, self.aux_keys, "aux_keys"), self.aux_width)
                if self.aux_keys
                else None
            )
            actions = (
                self.action_norm.normalize(ep.actions, "episode actions") if self.action_norm else ep.actions
            )
            state = pad_last(state, self.state_width)
            real = actions.shape[1]
            actions = pad_last(actions, self.action_width)
            dims = np.arange(actions.shape[1]) < real  # the task's own action dimensions (the rest: padding)
            T = len(ep.state)
            per_prompt = ep.hde is not None and ep.hde.ndim == 4  # a cache with every paraphrase's h^DE
            for t in range(T):
                obs, act, mask = window_indices(T, t, self.obs_horizon, self.action_horizon)
                p = 0 if self.prompt_choice == "first" else int(self.rng.integers(len(ep.task_prompts)))
                w: dict[str, Any] = {
                    "state": state[obs],
                    "actions": actions[act],
                    "action_mask": mask,
                    "action_dims": dims,
                    "task": self.task,
                    "task_prompt": ep.task_prompts[p],
                    "step_text": ep.step_texts[int(ep.step[t])],
                    "key": ep.key,
                    "t": t,
                }
                if self.use_rgb:
                    w["rgb"] = ep.rgb[obs]
                    w["frame"] = ep.rgb[t]
                    w["robot_state"] = pad_last(ep.state[t][None], self.robot_width)[0]
                if aux is not None:
                    w["aux"] = aux[obs]
                if self.use_hde:  # the h^DE of the window's own wording where the cache has every one
                    w["hde"] = ep.hde[p, t] if per_prompt else ep.hde[t]
                    w["hde_mask"] = ep.hde_mask[p, t] if per_prompt else ep.hde_mask[t]
                yield w


def pad_window(window: dict[str, Any]) -> dict[str, Any]:
    """A held-out padding item (:class:`motvla.data.pipeline.HeldOutShare`): ``window``'s shapes, no real action
    (``action_mask`` all false, so it adds nothing to a loss or error), key :data:`PAD_KEY`."""
    return {**window, "key": PAD_KEY, "action_mask": np.zeros_like(window["action_mask"])}


class _DecodeEpisode:
    def __init__(
        self,
        use_rgb: bool,
        use_hde: bool,
        state_dim: dict[str, int] | None,
        action_dim: int | None,
    ) -> None:
        self.use_rgb = use_rgb
        self.use_hde = use_hde
        self.state_dim = state_dim
        self.action_dim = action_dim

    def __call__(self, raw: dict[str, Any]) -> Episode:
        ep = Episode.from_wds(raw, load_rgb=self.use_rgb)
        if self.use_hde and ep.hde is None:
            raise BadSample(
                "use_hde=True but the episode has no cached h^DE (run `motvla data cache-features`)"
            )
        for k, d in (self.state_dim or {}).items():
            x = getattr(ep, k)
            if x is None:
                raise BadSample(f"the episode has no {k!r} array (state_keys asks for it)")
            if x.shape[1] != d:
                raise BadSample(f"{k} has {x.shape[1]} dims, the shard set's statistics have {d}")
        if self.action_dim is not None and ep.actions.shape[1] != self.action_dim:
            raise BadSample(f"actions have {ep.actions.shape[1]} dims, the statistics have {self.action_dim}")
        return ep


def collate_windows(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stacks windows into numpy arrays (``Loader`` turns them into tensors); strings stay lists."""
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = vals if isinstance(vals[0], str) else np.stack([np.asarray(v) for v in vals])
    return out


class EpisodeDataModule(L.LightningDataModule):
    """Episode shards cut into observation/action windows for stage 2."""

    def __init__(
        self,
        train: str | list[Source],
        val: str | list[Source] | None = None,
        obs_horizon: int = 5,
        action_horizon: int = 16,
        use_rgb: bool = True,
        use_hde: bool = False,
        state_keys: list[str] | None = None,
        prompt_choice: Literal["random", "first"] = "random",
        aux_keys: list[str] | None = None,
        normalize: bool = True,
        batch_size: int = 32,
        num_workers: int = 2,
        shuffle_buffer: int = 2000,
        samples_per_epoch: int | None = 4096,
        resample: bool = True,
        max_bad_fraction: float = 0.01,
        seed: int = 0,
        normalization: Literal["per_task", "joint"] = "per_task",
    ) -> None:
        """
        Args:
            train: episode shard set (a directory with a manifest holding normalisation statistics), or several,
                one per task, with sampling weights (``[{shards: DIR, weight: 1.0, name: TASK}, ...]``; default
                name: the manifest's ``env_id``): one action expert over every task, the paper's multitask
                recipe. Tasks whose state or action widths differ are padded with zeros to the widest; each
                window's ``action_dims`` marks its task's own action dimensions, and the loss counts only those.
            val: held-out episode shard set(s) for validation, ``motvla test`` and ``motvla predict``: one per
                training task (the same names, or the same order), normalised with that task's statistics
                (default: none, no validation).
            obs_horizon: H_I, observation frames per window (the paper: 5).
            action_horizon: H_A, actions per window.
            use_rgb: windows carry their frames (``rgb``, ``frame``, ``robot_state``); false decodes no images (an
                expert with ``use_images: false`` and no online h^DE).
            use_hde: windows carry the cached h^DE of their frame (``hde``, ``hde_mask``): the shards must be a
                feature cache (``motvla data cache-features``; stage 2's ``hde: cache``).
            state_keys: episode arrays concatenated into the state vector: ``state`` (the robot's joint
                positions / velocities and end-effector pose), ``privileged`` (the simulator's full
                state with object poses: the quick-validation variant) and/or ``extra`` (what ManiSkill's image
                observation modes give beside the frames, e.g. PickCube's goal: the visual variant). Default
                ``[state]``.
            prompt_choice: which task prompt paraphrase a window carries: ``random`` or ``first`` (the
                canonical one, as the feature cache uses by default). With a cache of every paraphrase's h^DE
                (``motvla data cache-features --prompts all``) the window's h^DE is its own wording's.
            aux_keys: episode arrays a window also carries as ``aux`` (normalised, over its observation frames)
                for a training-time auxiliary loss (stage 2's ``aux_weight``: e.g. ``[privileged]``, the object
                poses the visual policy's image features learn to locate); never an input of the policy.
            normalize: scale state and actions to [-1, 1] with the manifest's statistics
                (``motvla data stats DIR`` computes them).
            samples_per_epoch: windows per rank and epoch; ``None`` reads every window once (``resample: false``).
            batch_size: windows per batch, per process.
            num_workers: dataloader worker processes per process (0: load in the main process).
            shuffle_buffer: training windows held in the shuffle buffer (0: no shuffling); held-out sets are read in
                order.
            resample: training shards are drawn with replacement, an endless seeded stream (false: each process and
                worker reads its split of the shards in turn).
            max_bad_fraction: largest share of bad episodes (undecodable, truncated shards) skipped with a
                warning, per worker; more stops the run with an error naming them (0.01: 1%).
            seed: seed of the shard draws, shuffle and prompt choice (each training process adds its rank).
            normalization: with several tasks, ``per_task`` (each task scaled to [-1, 1] by its own statistics:
                the default, so that a task with small motions is not squeezed by another's large ones) or
                ``joint`` (one set over every task's frames, which needs equal widths). One task: its own.
        """
        super().__init__()
        self.save_hyperparameters()
        if samples_per_epoch is None and resample:
            raise ConfigError("samples_per_epoch=None (one pass over the shards) needs resample=False")
        if obs_horizon < 1 or action_horizon < 1:
            raise ConfigError(
                f"obs_horizon and action_horizon must be >= 1, got {obs_horizon}, {action_horizon}"
            )
        if prompt_choice not in ("random", "first"):
            raise ConfigError(f"prompt_choice must be 'random' or 'first', got {prompt_choice!r}")
        self.state_keys = tuple(state_keys or ["state"])
        bad = [k for k in self.state_keys if k not in ("state", "privileged", "extra")]
        if bad or not self.state_keys:
            raise ConfigError(
                f"state_keys must be a non-empty list of 'state' / 'privileged' / 'extra', got {state_keys}"
            )
        self.aux_keys = tuple(aux_keys or [])
        bad = [k for k in self.aux_keys if k not in ("state", "privileged", "extra")]
        if bad:
            raise ConfigError(f"aux_keys must name 'state' / 'privileged' / 'extra' arrays, got {aux_keys}")
        if self.aux_keys and not normalize:
            raise ConfigError(
                "aux_keys targets are normalised with the manifest's statistics: set normalize: true"
            )
        if normalization not in ("per_task", "joint"):
            raise ConfigError(f"normalization must be 'per_task' or 'joint', got {normalization!r}")
        self.train_sources = sources_of(train, "data.train")
        self.val_sources = sources_of(val, "data.val") if val is not None else None
        self.tasks: list[Task] = []
        self.state_norm: dict[str, Normalizer] | None = None
        self.action_norm: Normalizer | None = None

    @property
    def state_dim(self) -> int:
        """Width of the concatenated state vector (after :meth:`setup`): the widest task's."""
        return max(t.state_width(self.state_keys) for t in self.tasks)

    @property
    def aux_dim(self) -> int:
        """Width of the ``aux`` target (after :meth:`setup`); 0 without ``aux_keys``."""
        return max(t.state_width(self.aux_keys) for t in self.tasks) if self.aux_keys else 0

    @property
    def action_dim(self) -> int:
        """Width of the action vector (after :meth:`setup`): the widest task's."""
        return max(t.action_dim for t in self.tasks)

    def setup(self, stage: str | None = None) -> None:
        hp = self.hparams
        keys = tuple(dict.fromkeys((*self.state_keys, *self.aux_keys)))
        tasks = [read_task(src, keys, hp.normalize) for src in self.train_sources]
        names = [t.name for t in tasks]
        if len(set(names)) < len(names):
            raise ConfigError(
                f"data.train names the tasks {names}: each needs its own name (give the sources `name:`)"
            )
        check_tasks_agree(tasks, self.hparams.use_rgb, self.hparams.use_hde)
        if hp.normalize and hp.normalization == "joint" and len(tasks) > 1:
            joint = joint_stats([t.stats for t in tasks], (*keys, "actions"), names)
            for t in tasks:
                t.stats = joint
        if hp.normalize:
            for t in tasks:
                where = f"{t.shards}/manifest.json stats."  # non-finite statistics are refused, named
                t.state_norm = {k: Normalizer(t.stats[k], where=where + k) for k in keys}
                t.action_norm = Normalizer(t.stats["actions"], where=where + "actions")
        self.tasks = tasks
        # one task's manifest, statistics and normalisers (what a single-task run has always read)
        self.manifest, self.stats = tasks[0].manifest, tasks[0].stats
        self.state_norm, self.action_norm = tasks[0].state_norm, tasks[0].action_norm
        if self.val_sources is not None:
            self.val_tasks = self._pair_val(tasks)
            for t, v in zip(tasks, self.val_tasks, strict=True):
                self._check_val_agrees(t, v)

    # What the model is built from in the training set's manifest and the held-out set must share.
    _SHARED = ("format", "image_size", "control_mode", "camera")

    def _pair_val(self, tasks: list[Task]) -> list[Task]:
        """The held-out set of each training task: by name where the held-out sources are named or recorded (their
        manifest's ``env_id``), else in order."""
        val = self.val_sources
        if len(val) != len(tasks):
            raise ConfigError(
                f"data.val has {len(val)} shard set(s) but data.train {len(tasks)} task(s): give one held-out set "
                "per task (or none)."
            )
        keys = tuple(dict.fromkeys((*self.state_keys, *self.aux_keys)))
        held = [read_task(src, keys, normalize=False) for src in val]
        if len(tasks) == 1:
            return held
        by_name = {h.name: h for h in held}
        if set(by_name) == {t.name for t in tasks}:
            return [by_name[t.name] for t in tasks]
        return held

    def _check_val_agrees(self, task: Task, held: Task) -> None:
        """The held-out episodes are normalised with the training set's statistics and fed to a model built from
        it: every size and setting they share must agree (both named), or validation fails deep in the model."""
        hp = self.hparams
        train, val = task.manifest, held.manifest
        for k in self._SHARED:
            if k == "image_size" and not hp.use_rgb:
                continue
            if k in train and k in val and train[k] != val[k]:
                raise DataError(
                    f"data.val ({held.shards}) has {k} {val[k]!r} but data.train ({task.shards}) has {train[k]!r}; "
                    "validate on episodes recorded like the training ones (regenerate one of them)."
                )
        ts, vs = train.get("stats") or {}, val.get("stats") or {}
        for k in (*self.state_keys, "actions"):
            if k in ts and k in vs and len(ts[k]["min"]) != len(vs[k]["min"]):
                raise DataError(
                    f"data.val ({held.shards}) has {k} of width {len(vs[k]['min'])} but data.train ({task.shards}) "
                    f"{len(ts[k]['min'])}: another robot or action space; validate on episodes of the same one."
                )
        if hp.use_hde:
            tf, vf = train.get("features"), val.get("features")
            if vf is None:
                raise DataError(
                    f"data.use_hde reads the feature cache, but data.val ({held.shards}) holds none; write it with "
                    f"`motvla data cache-features --checkpoint <stage-1 ckpt> --shards <val episodes> --out {held.shards}`."
                )
            for k in ("hde_dim", "num_queries", "backbone"):
                if tf is not None and tf.get(k) != vf.get(k):
                    raise DataError(
                        f"the feature caches of data.train and data.val differ in {k} ({tf.get(k)!r} vs "
                        f"{vf.get(k)!r}): cache both with the same stage-1 checkpoint."
                    )

    def _dataset(self, train: bool) -> Mixture:
        hp = self.hparams
        t = getattr(self, "trainer", None)
        rank, world = (t.global_rank, t.world_size) if t is not None else (0, 1)
        many = len(self.tasks) > 1
        widths = (
            (
                self.state_dim,
                self.action_dim,
                self.aux_dim or None,
                max(t.state_width(("state",)) for t in self.tasks),
            )
            if many
            else (None, None, None, None)
        )
        pipes = []
        for i, (task, src) in enumerate(
            zip(self.tasks, self.train_sources if train else self.val_tasks, strict=True)
        ):
            spec = src.shards
            cutter = WindowCutter(
                hp.obs_horizon,
                hp.action_horizon,
                task.state_norm,
                task.action_norm,
                hp.use_rgb,
                hp.use_hde,
                # held-out windows: the same on every process (HeldOutShare); each task's prompts its own draw
                (hp.seed + rank if train else hp.seed) + 7919 * i,
                self.state_keys,
                hp.prompt_choice,
                self.aux_keys,
                task=i,
                state_width=widths[0],
                action_width=widths[1],
                aux_width=widths[2],
                robot_width=widths[3],
            )
            decode = _DecodeEpisode(
                hp.use_rgb,
                hp.use_hde,
                {k: n.dim for k, n in task.state_norm.items()} if task.state_norm else None,
                task.action_norm.dim if task.action_norm else None,
            )
            pipes.append(
                shard_pipeline(
                    shard_urls(spec, EPISODE_FORMAT),
                    tracker=BadDataTracker(hp.max_bad_fraction, min_samples=10, name=str(spec)),
                    decode=decode,
                    resample=hp.resample and train,
                    shuffle_buffer=hp.shuffle_buffer if train else 0,
                    seed=hp.seed + (rank if hp.resample and train else 0) + 7919 * i,
                    post=[cutter],
                    expected=shard_counts(spec),
                    held_out=None if train else HeldOutShare(rank, world, pad_window),
                )
            )
        n = hp.samples_per_epoch if train else None
        if n is not None:
            unit = hp.batch_size * max(1, hp.num_workers)
            n = max(unit, n // unit * unit)
        weights = [s.weight for s in self.train_sources] if train else [1.0] * len(pipes)
        return Mixture(pipes, weights, n, seed=hp.seed, world_size=world, rank=rank)

    def _loader(self, ds) -> Loader:
        nw = self.hparams.num_workers
        return Loader(
            ds,
            batch_size=self.hparams.batch_size,
            num_workers=nw,
            collate_fn=collate_windows,
            prefetch_factor=4 if nw else None,
            epoch=trainer_epoch(self),
        )

    def train_dataloader(self) -> Loader:
        return self._loader(self._dataset(train=True))

    def val_dataloader(self) -> Loader | list:
        return [] if self.val_sources is None else self._loader(self._dataset(train=False))

    def test_dataloader(self) -> Loader:
        """The held-out episodes (``val``), every window once (``motvla test``)."""
        return self._held_out("test")

    def predict_dataloader(self) -> Loader:
        """The held-out episodes (``val``), every window once (``motvla predict``)."""
        return self._held_out("predict")

    def _held_out(self, what: str) -> Loader:
        if self.val_sources is None:
            raise ConfigError(
                f"`motvla {what}` reads the held-out episodes, but data.val is not set; set data.val."
            )
        return self.val_dataloader()
