"""Stage 2: the action expert's diffusion policy (the paper's section 3.2, Algorithm 1).

The reasoning backbone (generalist + domain expert) is frozen and comes from a stage-1 checkpoint.
The action expert (:class:`motvla.model.action_expert.ActionExpert`) learns to predict the noise
added by diffusers' ``DDPMScheduler`` to normalised action chunks, conditioned on the last ``H_I``
frames, the robot state of those frames and h^DE. h^DE is either

* ``online``: computed by the frozen backbone from the current frame and the task prompt every step, or
* ``cache``: read from episode shards written once by ``motvla data cache-features`` (the scale
  path: training never loads the backbone; evaluation does, to reason on live frames), or
* ``none``: no fast-reasoning conditioning (the "w/o reasoning" ablation).

EMA weights (:class:`motvla.model.ema.ShardedEMA`: diffusers ``EMAModel``'s schedule, kept where the weights are
under ZeRO-3 / FSDP2) are used for validation sampling, rollouts and the exported policy. A checkpoint holds the
action expert, its EMA, the optimiser state and the policy's spec (:class:`motvla.inference.spec.PolicySpec`).

Logged: ``train/loss``, ``val/loss``, ``val/action_mse`` (open-loop, EMA weights, normalised units); with the aux
loss, ``{train,val,test}/loss`` is the optimised sum and ``/denoise_loss`` and ``/aux_loss`` its parts.
"""

from __future__ import annotations

from typing import Any, Literal

import lightning as L
import torch
import torch.nn.functional as F

from motvla.core.errors import CheckpointError, ConfigError
from motvla.data.pipeline import is_pad, real_count
from motvla.inference.checkpoints import backbone_ref, load_stage1
from motvla.inference.frames import hde_features
from motvla.model.action_expert import ActionExpert, ActionExpertConfig, ActionExpertOverrides
from motvla.model.config import overrides_dict
from motvla.model.diffusion import (
    Sampler,
    action_weights,
    denoise,
    sample_scheduler,
    scheduler_config,
    train_scheduler,
)
from motvla.model.ema import ShardedEMA, full_weights
from motvla.train.augment import random_shift
from motvla.train.optim import adamw_warmup_cosine, check_finite_grads, check_finite_loss, offloads_optimizer
from motvla.train.policy_spec import stage2_spec
from motvla.train.resume import OPTIMIZER_ARGS, check_resume, check_same_policy, schedule_total

HdeSource = Literal["online", "cache", "none"]


# Applied when resuming with other values (motvla.train.resume): validation's sampling, the stage-1 path (hash-checked).
RESUME_FREE = ("sampler", "num_inference_steps", "open_loop_batches", "backbone_ckpt")
# The optimiser, schedule and EMA: free when a checkpoint is tested or predicted from, fixed when training resumes.
TRAINING_ARGS = (*OPTIMIZER_ARGS, "ema_decay", "ema_power")


class ActionExpertDP(L.LightningModule):
    """Diffusion-policy training of the action expert over a frozen MoTVLA reasoning backbone."""

    def __init__(
        self,
        backbone_ckpt: str | None = "runs/de_sft/checkpoints/last.ckpt",
        hde: HdeSource = "online",
        expert: ActionExpertOverrides | None = None,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        prediction_type: Literal["epsilon", "sample"] = "epsilon",
        clip_sample: bool = True,
        sampler: Sampler = "ddim",
        num_inference_steps: int = 10,
        use_ema: bool = True,
        ema_decay: float = 0.9999,
        ema_power: float = 0.75,
        lr: float = 3e-4,
        weight_decay: float = 1e-6,
        betas: tuple[float, float] = (0.95, 0.999),
        warmup_steps: int = 200,
        total_steps: int | None = None,
        min_lr_ratio: float = 0.0,
        open_loop_batches: int = 2,
        init_seed: int = 0,
        aux_weight: float = 0.0,
        random_shift: int = 0,
    ) -> None:
        """
        Args:
            backbone_ckpt: the stage-1 checkpoint (``motvla fit --config stages/de_sft.yaml`` writes
                runs/de_sft/checkpoints/last.ckpt). Needed for ``hde: online`` and recorded for evaluation; with
                ``hde: cache`` the feature cache's own reference is used when this is unset.
            hde: where h^DE comes from: ``online`` (the frozen backbone, every step), ``cache`` (episode shards
                from ``motvla data cache-features``; set ``data.use_hde: true``) or ``none``.
            expert: ActionExpertConfig options (width, depth, heads, image_grid, use_images, ...); the action /
                state dims, horizons and h^DE width come from the data and the backbone.
            num_train_timesteps: the DDPMScheduler's diffusion steps (noise levels trained on).
            beta_schedule: the DDPMScheduler's noise schedule (diffusers' names: ``squaredcos_cap_v2``, ``linear``).
            prediction_type: what the expert predicts: ``epsilon`` (the noise) or ``sample`` (the clean chunk).
            clip_sample: clip the predicted clean chunk to [-1, 1] at each denoising step (diffusers').
            sampler: ``ddim`` or ``ddpm``, for validation and rollouts; recorded as the policy's default.
            num_inference_steps: denoising steps per chunk when sampling (1 to ``num_train_timesteps``; recorded).
            use_ema: validate, roll out and export an EMA of the expert's weights (false: the weights themselves).
            ema_decay: the EMA's largest decay (diffusers EMAModel's ``decay``).
            ema_power: the EMA's warm-up: decay at step t is ``1 - (1 + t)^-ema_power``, capped at ``ema_decay``.
            lr: AdamW's peak learning rate.
            weight_decay: AdamW's decoupled weight decay, on weight matrices only (biases and norms: none).
            betas: AdamW's (beta1, beta2).
            warmup_steps: optimiser steps of linear warm-up to ``lr``.
            total_steps: the schedule's length in optimiser steps (default: the trainer's ``max_steps``).
            min_lr_ratio: cosine decay after warm-up to ``min_lr_ratio * lr`` at ``total_steps`` (0: to zero).
            open_loop_batches: validation batches sampled end to end (EMA weights) for ``val/action_mse``.
            init_seed: seed of the action expert's initial weights.
            aux_weight: > 0 adds an auxiliary loss (times this weight) that predicts ``data.aux_keys`` (e.g. the
                privileged object poses) from each frame's visual tokens: a training-time signal that teaches the
                image encoder where the objects are; the policy never reads it. Logged as ``train/aux_loss``.
            random_shift: > 0 shifts each training window's frames by up to this many pixels (edge-padded, one
                shift per window), diffusion policy's random-crop augmentation; 0 = none. Never at evaluation.
        """
        super().__init__()
        self.save_hyperparameters()
        # a plain dict in the checkpoint (named and checked here; the parser already checked a YAML's)
        self.hparams["expert"] = overrides_dict(expert, ActionExpertConfig, "expert")
        if hde not in ("online", "cache", "none"):
            raise ConfigError(f"hde must be 'online', 'cache' or 'none', got {hde!r}")
        if aux_weight < 0 or random_shift < 0:
            raise ConfigError(f"aux_weight and random_shift must be >= 0, got {aux_weight}, {random_shift}")
        if hde == "online" and not backbone_ckpt:
            raise ConfigError("hde: online needs backbone_ckpt (a stage-1 checkpoint)")
        self.sched_config = scheduler_config(num_train_timesteps, beta_schedule, prediction_type, clip_sample)
        self.noise_scheduler = train_scheduler(self.sched_config)
        sample_scheduler(self.sched_config, sampler, num_inference_steps)  # validates the options now
        self.expert: ActionExpert | None = None
        self.task_names: list[
            str
        ] = []  # the data's tasks (configure_model): a mixture logs each one's held-out loss
        self.backbone = None
        self._ema: ShardedEMA | None = None
        self._ema_loaded: tuple[dict[str, torch.Tensor], int] | None = None  # from a checkpoint, until built
        # the EMA copy for evaluation (in a list: not a registered submodule, so not in the state dict)
        self._eval: list[ActionExpert] = []
        self.meta: dict[str, Any] = {}

    # ------------------------------------------------------------------ model

    def _datamodule(self):
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is None or not hasattr(dm, "stats"):
            raise ConfigError(
                "ActionExpertDP needs an EpisodeDataModule (data.class_path: motvla.data.EpisodeDataModule)"
            )
        if dm.stats is None:
            raise ConfigError("the action expert needs normalised data: set data.normalize: true")
        return dm

    def setup(self, stage: str) -> None:
        # Denormal floats appear in the optimiser / EMA state after a few hundred steps and make CPU matmuls
        # several times slower (measured: 100 -> 565 ms per step); flushing them to zero costs nothing.
        torch.set_flush_denormal(True)

    def configure_model(self) -> None:
        if self.expert is not None:
            return
        hp = self.hparams
        dm = self._datamodule()
        dh = dm.hparams
        hde_dim, num_queries, ref, backbone_image = None, 16, None, None
        conditioning = "domain_expert"
        if hp.hde == "online":
            if not dh.use_rgb:
                raise ConfigError("hde: online reasons on the current frame: set data.use_rgb: true")
            self.backbone, meta = load_stage1(hp.backbone_ckpt)
            cfg = self.backbone.config
            hde_dim, num_queries = cfg.hidden_size, cfg.num_queries
            ref = backbone_ref(meta)
            backbone_image = cfg.vision.image_size if cfg.vision is not None else None
        elif hp.hde == "cache":
            if not dh.use_hde:
                raise ConfigError(
                    "hde: cache reads h^DE from the episode shards: set data.use_hde: true and point data.train at "
                    "the output of `motvla data cache-features`."
                )
            from motvla.train.features import feature_cache

            cache = feature_cache(dm, hp.backbone_ckpt)
            hde_dim, num_queries = cache["hde_dim"], cache["num_queries"]
            ref = cache["backbone"]
            conditioning = cache.get("conditioning", "domain_expert")
            backbone_image = cache.get("image_size")
        overrides = dict(hp.expert or {})
        use_images = overrides.pop("use_images", True)
        if use_images and not dh.use_rgb:
            raise ConfigError(
                "the action expert sees images (expert.use_images: true) but data.use_rgb is false"
            )
        aux_dim = getattr(dm, "aux_dim", 0)
        if hp.aux_weight > 0 and not aux_dim:
            raise ConfigError(
                "aux_weight > 0 needs a target: set data.aux_keys (e.g. [privileged], the object poses)"
            )
        if hp.aux_weight > 0 and not use_images:
            raise ConfigError("aux_weight trains the image encoder: it needs expert.use_images: true")
        if hp.random_shift and not use_images:
            raise ConfigError("random_shift augments the frames: it needs expert.use_images: true")
        derived = {
            "action_dim": (dm.action_dim, "the data's actions (the widest task's)"),
            "state_dim": (dm.state_dim, "the data's state (data.state_keys)"),
            "action_horizon": (dh.action_horizon, "data.action_horizon"),
            "obs_horizon": (dh.obs_horizon, "data.obs_horizon"),
            "hde_dim": (hde_dim, "the stage-1 backbone's hidden size"),
            "num_queries": (num_queries, "the stage-1 backbone's queries"),
            "image_size": (dm.manifest.get("image_size", 64), "the episodes' frames (their manifest)"),
            "aux_dim": (aux_dim if hp.aux_weight > 0 else 0, "data.aux_keys (with aux_weight > 0)"),
        }
        for k, (v, source) in derived.items():
            if k in overrides and overrides[k] != v:
                raise ConfigError(
                    f"model.expert.{k}={overrides[k]!r} but {source} gives {v!r}; leave model.expert.{k} unset "
                    "(the action expert takes it from the data and the backbone) or change that side."
                )
        cfg = ActionExpertConfig.from_dict(
            {**{k: v for k, (v, _) in derived.items()}, "use_images": use_images, **overrides}
        )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(hp.init_seed)
            self.expert = ActionExpert(cfg)
        if hp.hde == "online" and getattr(getattr(self._trainer, "strategy", None), "zero_stage_3", False):
            raise ConfigError(
                "hde: online reasons with the stage-1 backbone inside the training step, and ZeRO-3 would partition "
                "that frozen backbone too. Under ZeRO-3 train from a feature cache (hde: cache, `motvla data "
                "cache-features`: the scale path), or use ddp / deepspeed_zero2 / fsdp2 for online h^DE."
            )
        if self._device_mesh is not None:  # FSDP2 (ModelParallelStrategy)
            from motvla.train.strategies import shard_action_expert

            shard_action_expert(self.expert, self._device_mesh)
        self.task_names = [t.name for t in getattr(dm, "tasks", [])]
        self.spec = stage2_spec(dm, cfg, self.sched_config, hp, conditioning, ref, backbone_image)
        self.meta = {"stage": "ae_dp", **self.spec.to_dict()}  # what a checkpoint records beside the weights

    def state_dict(self, *args, **kwargs):
        # the frozen backbone is not part of this stage's state (the checkpoint references it)
        sd = super().state_dict(*args, **kwargs)
        return {k: v for k, v in sd.items() if not k.startswith("backbone.")}

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        if self.backbone is not None:
            state_dict = {**state_dict, **{f"backbone.{k}": v for k, v in self.backbone.state_dict().items()}}
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.backbone is not None:
            self.backbone.eval()
        return self

    # ------------------------------------------------------------------ conditioning

    @torch.no_grad()
    def online_hde(
        self, frames: torch.Tensor, prompts: list[str], states: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """h^DE (B, Q, D) and its mask (B, Q) of the frozen backbone for (B, H, W, 3) uint8 frames + task prompts
        (+ the raw robot states (B, D_s) of those frames, for a backbone with a state token)."""
        return hde_features(self.backbone, frames, prompts, states)

    def observation(self, batch: dict[str, Any], expert: ActionExpert | None = None) -> dict[str, Any]:
        """What the action expert is conditioned on: :meth:`ActionExpert.encode_condition`'s arguments."""
        expert = expert or self.expert
        hde = hde_mask = None
        if self.hparams.hde == "online":
            hde, hde_mask = self.online_hde(batch["frame"], batch["task_prompt"], batch.get("robot_state"))
        elif self.hparams.hde == "cache":
            hde, hde_mask = batch["hde"], batch["hde_mask"]
        rgb = batch.get("rgb") if expert.config.use_images else None
        if rgb is not None and self.training and self.hparams.random_shift:
            rgb = random_shift(rgb, self.hparams.random_shift)
        return {"state": batch["state"], "rgb": rgb, "hde": hde, "hde_mask": hde_mask}

    def condition(self, batch: dict[str, Any], expert: ActionExpert | None = None):
        expert = expert or self.expert
        return expert.encode_condition(**self.observation(batch, expert))

    # ------------------------------------------------------------------ steps

    def _loss(
        self, batch, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(the denoising loss, the auxiliary loss or None): masked actions and padded rows weigh nothing in either."""
        actions = batch["actions"].float()
        B = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, device=actions.device)
        k = torch.randint(
            0,
            self.noise_scheduler.config.num_train_timesteps,
            (B,),
            generator=generator,
            device=actions.device,
        )
        noisy = self.noise_scheduler.add_noise(actions, noise, k)
        aux = self.expert.config.aux_dim > 0 and "aux" in batch
        out = self.expert(noisy, k, return_aux=aux, **self.observation(batch))
        pred = (out[0] if aux else out).float()
        target = noise if self.hparams.prediction_type == "epsilon" else actions
        mask = action_weights(batch, pred.dtype)
        per_row = (F.mse_loss(pred, target, reduction="none") * mask).flatten(1).sum(1)
        weight = mask.flatten(1).sum(1)
        loss = per_row.sum() / weight.sum().clamp(min=1)
        self._rows = (per_row.detach(), weight)  # per task, in _objective
        if not aux:
            return loss, None
        err = F.mse_loss(out[1].float(), batch["aux"].float(), reduction="none")
        rows = batch["action_mask"].any(-1).to(err.dtype)  # a padded row (held-out padding): no real action
        per_row = err.reshape(B, -1).mean(-1)
        return loss, (per_row * rows).sum() / rows.sum().clamp(min=1)

    def _objective(
        self, batch, generator: torch.Generator | None, stage: str, batch_size: int
    ) -> torch.Tensor:
        """The optimised loss (denoising + aux_weight x aux), logged as ``<stage>/loss`` with its parts: the denoising
        loss alone as ``<stage>/denoise_loss`` and the auxiliary one as ``<stage>/aux_loss`` where there is one (so
        that runs with and without the aux loss compare on ``denoise_loss``)."""
        loss, aux_loss = self._loss(batch, generator)
        sync = stage != "train"
        if sync and len(self.task_names) > 1 and "task" in batch:  # each task's loss, every task each batch
            per_row, weight = self._rows
            real = ~torch.tensor([is_pad(k) for k in batch["key"]], device=per_row.device)
            for i, name in enumerate(self.task_names):
                sel = batch["task"].to(per_row.device) == i
                self.log(f"{stage}/{name}/loss", per_row[sel].sum() / weight[sel].sum().clamp(min=1),
                         batch_size=int((sel & real).sum()), sync_dist=True)  # fmt: skip
        if aux_loss is not None:
            self.log(f"{stage}/denoise_loss", loss, batch_size=batch_size, sync_dist=sync)
            self.log(f"{stage}/aux_loss", aux_loss, batch_size=batch_size, sync_dist=sync)
            loss = loss + self.hparams.aux_weight * aux_loss
        self.log(f"{stage}/loss", loss, prog_bar=stage == "train", batch_size=batch_size, sync_dist=sync)
        return loss

    def training_step(self, batch, batch_idx):
        loss = self._objective(batch, None, "train", batch["actions"].shape[0])
        self._batch_keys = [f"{k}@{int(t)}" for k, t in zip(batch["key"], batch["t"], strict=True)]
        check_finite_loss(loss, self.global_step, self._batch_keys)
        return loss

    def on_before_optimizer_step(self, optimizer) -> None:
        # after backward, before the update: a non-finite gradient stops the run with the weights untouched
        check_finite_grads(self.named_parameters(), self.global_step, getattr(self, "_batch_keys", None))

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        # right after the update (not in on_train_batch_end, which runs after the checkpoint callbacks): a
        # checkpoint written at step N holds the EMA of step N
        if self.ema is not None:
            self.ema.step()

    @property
    def ema(self) -> ShardedEMA | None:
        """The EMA, built on first use: by then the strategy has laid the weights out as they train (DeepSpeed
        partitions them in ``deepspeed.initialize``, after ``configure_model``), and a resumed run's averages are
        cut to this process's part."""
        if self._ema is None and self.hparams.use_ema and self.expert is not None:
            self._ema = ShardedEMA(self.expert, decay=self.hparams.ema_decay, power=self.hparams.ema_power)
            if self._ema_loaded is not None:
                self._ema.load_full_state(*self._ema_loaded)
                self._ema_loaded = None
        return self._ema

    def ema_weights(self) -> dict[str, torch.Tensor]:
        """The expert's evaluation weights (its EMA, else its weights) as whole tensors. Under ZeRO-3 / FSDP2 this
        gathers them: every process must call it."""
        return self.ema.full_state() if self.ema is not None else full_weights(self.expert)

    def ema_expert(self, weights: dict[str, torch.Tensor] | None = None) -> ActionExpert:
        """A whole, unsharded action expert holding the EMA weights (the weights used for evaluation), on this
        module's device. Gathers them (every process must call it) unless ``weights`` (:meth:`ema_weights`) are given."""
        m = ActionExpert(self.expert.config)
        m.load_state_dict(weights if weights is not None else self.ema_weights())
        return m.to(self.device).eval()

    @property
    def _eval_expert(self) -> ActionExpert:
        return self._eval[0]

    def _set_eval_expert(self) -> None:
        self._eval[:] = [self.ema_expert()]

    def on_validation_epoch_start(self) -> None:
        self._set_eval_expert()

    def on_test_epoch_start(self) -> None:
        self._set_eval_expert()

    def test_step(self, batch, batch_idx, dataloader_idx: int = 0):
        """``motvla test``: the held-out split's denoising loss and open-loop action error (EMA weights, the
        configured sampler) on every batch, logged as ``test/loss`` and ``test/action_mse``."""
        B = real_count(batch["key"])  # held-out padding has no real action and no weight
        g = torch.Generator(device=batch["actions"].device).manual_seed(batch_idx)
        self._objective(batch, g, "test", B)
        self.log(
            "test/action_mse", self.open_loop_mse(batch, self._eval_expert, g), batch_size=B, sync_dist=True
        )

    def on_predict_epoch_start(self) -> None:
        from motvla.data.stats import Normalizer

        self._set_eval_expert()
        self._action_norm = Normalizer(self.meta["normalization"]["actions"])

    @torch.no_grad()
    def predict_step(self, batch, batch_idx, dataloader_idx: int = 0) -> list[dict[str, Any]]:
        """``motvla predict``: the action chunk (H_A, D_a) sampled for each held-out window, in the environment's
        units, beside the demonstration's actions (the real ones, ``action_mask``)."""
        g = torch.Generator(device=batch["actions"].device).manual_seed(batch_idx)
        pred = self.sample(batch, self._eval_expert, g).float().cpu().numpy()
        norm = self._action_norm
        demo = batch["actions"].float().cpu().numpy()
        mask = batch["action_mask"].cpu().numpy()
        out = []
        for i in range(pred.shape[0]):
            if is_pad(batch["key"][i]):
                continue
            out.append(
                {
                    "key": batch["key"][i],
                    "t": int(batch["t"][i]),
                    "task_prompt": batch["task_prompt"][i],
                    "step_text": batch["step_text"][i],
                    "actions": norm.unnormalize(pred[i], "predicted actions").tolist(),
                    "demo_actions": norm.unnormalize(demo[i][mask[i]], "demo actions").tolist(),
                }
            )
        return out

    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        B = real_count(batch["key"])  # held-out padding has no real action and no weight
        g = torch.Generator(device=batch["actions"].device).manual_seed(batch_idx)
        self._objective(batch, g, "val", B)
        if batch_idx < self.hparams.open_loop_batches:
            mse = self.open_loop_mse(batch, self._eval_expert, g)
            self.log("val/action_mse", mse, batch_size=B, sync_dist=True)

    @torch.no_grad()
    def sample(self, batch, expert: ActionExpert | None = None, generator=None) -> torch.Tensor:
        """Normalised action chunks (B, H_A, D_a) sampled with the configured sampler."""
        expert = expert or self.ema_expert()
        cond, cond_mask = self.condition(batch, expert)
        sched = sample_scheduler(self.sched_config, self.hparams.sampler, self.hparams.num_inference_steps)
        return denoise(expert, sched, cond, cond_mask, generator)

    def open_loop_mse(self, batch, expert=None, generator=None) -> torch.Tensor:
        pred = self.sample(batch, expert, generator)
        mask = action_weights(batch, pred.dtype)
        err = (pred - batch["actions"].float()) ** 2 * mask
        return err.sum() / mask.sum().clamp(min=1)

    # ------------------------------------------------------------------ optimisation

    def configure_optimizers(self):
        hp = self.hparams
        return adamw_warmup_cosine(
            self.expert.parameters(),
            lr=hp.lr,
            betas=hp.betas,
            weight_decay=hp.weight_decay,
            warmup_steps=hp.warmup_steps,
            total_steps=hp.total_steps,
            min_lr_ratio=hp.min_lr_ratio,
            trainer_max_steps=self.trainer.max_steps,
            cpu_adam=offloads_optimizer(self.trainer.strategy),
        )

    # ------------------------------------------------------------------ checkpoints

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # every process writes this (the averages are gathered whole), so a checkpoint of any strategy resumes
        # under any other and the policy reads its weights without consolidating shards
        checkpoint["motvla"] = {
            **self.meta,
            "ema_state_dict": self.ema_weights(),
            "schedule_total": schedule_total(self),
        }
        if self.ema is not None:
            checkpoint["ema"] = self.ema.state_dict()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        check_resume(checkpoint, self, "ae_dp", RESUME_FREE, TRAINING_ARGS)
        meta = checkpoint.get("motvla")
        if meta is None or meta.get("stage") != "ae_dp":
            raise CheckpointError(
                "this checkpoint was not written by the ae_dp stage (no 'motvla' section with stage 'ae_dp'); "
                "resume with a checkpoint of `motvla fit --config stages/ae_dp.yaml`."
            )
        check_same_policy(meta, self.meta)
        if self.hparams.use_ema:
            if "ema" not in checkpoint:
                raise CheckpointError(
                    "the checkpoint has no EMA state but this run uses EMA (model.use_ema: true)"
                )
            # diffusers' EMAModel state (checkpoints before ShardedEMA) has the same step counter
            step = checkpoint["ema"]["optimization_step"]
            self._ema, self._ema_loaded = None, (meta["ema_state_dict"], step)
