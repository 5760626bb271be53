"""Stage 0: generalist pre-training for small backbones (``motvla fit --config stages/generalist_pretrain.yaml``).

The paper starts from a pre-trained generalist (BAGEL) and names pre-training a small one as future work. This stage
trains the generalist side of the shared MoTVLA backbone (language model, vision tower, connector) autoregressively:
next-token loss on the answers of general data (the procedural shapes VQA, robot-scene descriptions), each answer
as dialogue after its prompt. The domain expert and the queries are untouched (frozen, never in the loss), and
the robot motion-step labels, which are the domain expert's targets, are refused as data.

With ``scene_loss_weight > 0`` (an option: 0, the paper's setting of next-token loss only, is the shipped one) an
auxiliary loss meant to teach the vision side to see is added: a small head pools the generalist's hidden states at a robot-scene frame's
image tokens and regresses the frame's scene quantities written from the simulator's privileged state (positions of
the gripper and the cubes, their offsets, the finger gap, heights, holding: :func:`motvla.data.scenes.scene_vector`).
The paper's generalist comes with a vision tower pre-trained on web-scale images; a tower trained from scratch on
a few thousand question-answer pairs learns the questions' language and not to look, and this loss is the small
backbone's attempt at a stand-in for that pre-training (on the embedded default it does not make the model read the
frames: docs/visual_policy.md, "Teaching it to see"). The head is stage 0's own (kept in its checkpoints for resuming, never
in the backbone stage 1 loads).

Its checkpoint holds the trained generalist side; stage 1 starts from it with ``model.generalist_ckpt`` (the expert
mirrored from the trained generalist, the base fingerprinted from its tensors). The module is the stage-1 module
with another objective, so it shares the backbone, the data format, the strategies and the checkpoint conventions.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import torch
from torch import nn

from motvla.core.errors import CheckpointError, ConfigError, DataError
from motvla.data.pipeline import real_count
from motvla.data.scenes import DECIMETRE, SCENE_FIELDS
from motvla.model.backbone import COMPONENTS, EXPERT_SIDE, component_of
from motvla.model.config import BackboneOverrides, Preset
from motvla.train.de_sft import DomainExpertSFT
from motvla.train.optim import check_finite_loss
from motvla.train.records import slow_records

GENERALIST_SIDE = [c for c in COMPONENTS if c not in EXPERT_SIDE]
"""What stage 0 trains by default: everything but the expert's side (expert, queries, state token)."""


SCENE_HEAD = "scene_head."
"""The state-dict prefix of the auxiliary scene head (stage 0's own, not the backbone's)."""


OFFSETS = [i for i, f in enumerate(SCENE_FIELDS) if " - gripper " in f]
"""The cube - gripper offsets among :data:`motvla.data.scenes.SCENE_FIELDS`: their error is reported in cm."""
CM_PER_UNIT = 100.0 / DECIMETRE
"""Scene quantities are in decimetres (:data:`motvla.data.scenes.DECIMETRE` per metre)."""


class SceneHead(nn.Module):
    """Attention pooling of a frame's image-token hidden states (one learned query) -> the scene quantities."""

    def __init__(self, width: int, heads: int, out_dim: int) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, width) * width**-0.5)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.out = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, width), nn.GELU(), nn.Linear(width, out_dim)
        )

    def forward(self, hidden: torch.Tensor, image_mask: torch.Tensor) -> torch.Tensor:
        """``hidden`` (R, T, D) and ``image_mask`` (R, T) bool -> (R, out_dim)."""
        q = self.query.expand(len(hidden), -1, -1).to(hidden.dtype)
        pooled, _ = self.attn(q, hidden, hidden, key_padding_mask=~image_mask, need_weights=False)
        return self.out(pooled[:, 0])


class GeneralistPretrain(DomainExpertSFT):
    """Stage 0: next-token training of the generalist side on general data (see the module docstring)."""

    STAGE = "generalist_pretrain"

    def __init__(
        self,
        preset: Preset | None = "debug",
        generalist_dir: str | None = None,
        vision_dir: str | None = None,
        bagel_dir: str | None = None,
        init_dir: str | None = None,
        model_overrides: BackboneOverrides | None = None,
        trainable: list[str] | None = None,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        betas: tuple[float, float] = (0.9, 0.95),
        warmup_steps: int = 100,
        total_steps: int | None = None,
        min_lr_ratio: float = 0.1,
        init_seed: int = 0,
        max_val_records: int = 2000,
        chunked_loss: bool = True,
        predict_max_new_tokens: int = 32,
        activation_checkpointing: bool = False,
        scene_loss_weight: float = 0.0,
    ) -> None:
        """
        Args:
            preset: random init of a named preset (``debug``, ``small``, ``0.5b``, ``7b``): pre-training from
                scratch. Exactly one of preset / generalist_dir / bagel_dir / init_dir, as in stage 1.
            generalist_dir: local HF Qwen2/Qwen2.5 directory (continued pre-training).
            vision_dir: local SigLIP directory, the vision tower beside ``generalist_dir`` (default: none).
            bagel_dir: local BAGEL checkpoint directory (continued pre-training).
            init_dir: a directory written by ``MoTVLA.save_pretrained``.
            model_overrides: MoTVLAConfig fields applied on top (e.g. ``{num_queries: 24}``).
            trainable: parts to train; default the generalist side the model has (``generalist``, ``vision``,
                ``connector``). The expert's side (``expert``, ``queries``, ``state``, ``.exp.`` parameters) is refused.
            lr: AdamW's peak learning rate.
            weight_decay: AdamW's decoupled weight decay, on weight matrices only (biases and norms: none).
            betas: AdamW's (beta1, beta2).
            warmup_steps: optimiser steps of linear warm-up to ``lr``.
            total_steps: the schedule's length in optimiser steps (default: the trainer's ``max_steps``).
            min_lr_ratio: cosine decay after warm-up to ``min_lr_ratio * lr`` at ``total_steps``.
            init_seed: seed the backbone is built under (a preset's weights, a new vision connector).
            max_val_records: validation predictions kept per run for the metrics callback.
            chunked_loss: compute the loss through the head chunk by chunk over the vocabulary, without the (N, V)
                logits (as in stage 1); False applies ``lm_head`` and ``F.cross_entropy``.
            predict_max_new_tokens: longest answer ``motvla predict`` generates per sample.
            activation_checkpointing: recompute each trained layer's activations in backward instead of keeping
                them (less memory, one more forward).
            scene_loss_weight: weight of the auxiliary scene loss (module docstring) beside the next-token loss;
                0 (the paper's setting) trains on the next-token loss alone. The robot-scene shards must carry
                the scene quantities (``motvla data default`` writes them; older shards: ``motvla data scenes``).
        """
        if scene_loss_weight < 0:
            raise ConfigError(f"model.scene_loss_weight must be >= 0, got {scene_loss_weight}")
        expert_side = [t for t in trainable or () if t in EXPERT_SIDE or ".exp." in t]
        if expert_side:
            raise ConfigError(
                f"stage 0 trains the generalist side only; {expert_side} are the domain expert's (stage 1 trains "
                "them): drop them from model.trainable."
            )
        fixed = {"variant": "generalist", "slow_loss_weight": 1.0, "generalist_ckpt": None, "lora_rank": 0}
        super().__init__(
            preset=preset,
            generalist_dir=generalist_dir,
            vision_dir=vision_dir,
            bagel_dir=bagel_dir,
            init_dir=init_dir,
            model_overrides=model_overrides,
            trainable=trainable,
            lr=lr,
            weight_decay=weight_decay,
            betas=betas,
            warmup_steps=warmup_steps,
            total_steps=total_steps,
            min_lr_ratio=min_lr_ratio,
            init_seed=init_seed,
            max_val_records=max_val_records,
            chunked_loss=chunked_loss,
            predict_max_new_tokens=predict_max_new_tokens,
            activation_checkpointing=activation_checkpointing,
            **fixed,
        )
        # Lightning records this class's own arguments; the stage-1 ones fixed here are recorded too (the backbone
        # is rebuilt from them)
        self.hparams.update(fixed)
        self.save_hyperparameters({"scene_loss_weight": scene_loss_weight})
        self.scene_head: SceneHead | None = None

    def _default_trainable(self, model) -> list[str]:
        """The generalist side this model has (a Qwen2 directory without SigLIP has no vision tower)."""
        groups = model.parameter_groups()
        return [g for g in GENERALIST_SIDE if groups[g]]

    def configure_model(self) -> None:
        if self.model is not None:
            return
        self._check_data()
        super().configure_model()
        if self.hparams.scene_loss_weight > 0:
            c = self.model.config
            self.scene_head = SceneHead(c.hidden_size, c.num_attention_heads, len(SCENE_FIELDS))
        on_expert_side = [n for n in self.trainable_names if component_of(n) in EXPERT_SIDE]
        if on_expert_side:  # a glob the constructor could not tell (e.g. "layers.*")
            raise ConfigError(
                f"stage 0 trains the generalist side only; model.trainable selects the domain expert's "
                f"{on_expert_side[:5]}: narrow it to the generalist's parameters."
            )

    def _check_data(self) -> None:
        dm = self._datamodule()
        if dm is None:
            return
        mode = getattr(dm, "hparams", {}).get("answer_mode")
        if mode != "slow":
            raise ConfigError(
                f"stage 0 trains on answers as dialogue: set data.answer_mode: slow (it is {mode!r}); "
                "stages/generalist_pretrain.yaml sets it."
            )
        # held-out motion steps are allowed: scoring the generalist's slow reasoning of them measures what it was
        # never taught (the paper's generalist-only row)
        motion = dm.motion_step_sources(held_out=False) if hasattr(dm, "motion_step_sources") else []
        if motion:
            raise ConfigError(
                f"stage 0 never trains on robot motion steps (the domain expert's labels), but these training sources "
                f"hold them: {motion}. Use general data only (data/default/shapes, data/default/maniskill/*/scenes)."
            )

    # ------------------------------------------------------------------ steps

    def _scene_loss(self, batch, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int] | None:
        """The auxiliary scene loss (mean squared error over the quantities that apply), the mean absolute error of
        the cube - gripper offsets in cm, and the number of rows with scene quantities; None without any."""
        target = batch.get("scene")
        if self.scene_head is None or target is None:
            return None
        target = torch.as_tensor(target, device=hidden.device).float()
        rows = ~torch.isnan(target).all(1)
        image = batch["input_ids"] == self.model.image_token_id
        rows &= image.any(1)
        if not rows.any():
            return None
        if target.shape[1] != self.scene_head.out[-1].out_features:
            raise DataError(
                f"the scene quantities have {target.shape[1]} values, the scene head predicts "
                f"{self.scene_head.out[-1].out_features}: regenerate the scene shards with this version "
                "(`motvla data scenes`)"
            )
        pred = self.scene_head(hidden[rows], image[rows]).float()
        t = target[rows]
        have = ~torch.isnan(t)
        err = torch.where(have, pred - torch.nan_to_num(t), torch.zeros_like(pred))
        loss = err.square().sum() / have.sum().clamp(min=1)
        off = have[:, OFFSETS]
        cm = err[:, OFFSETS].abs().sum() / off.sum().clamp(min=1) * CM_PER_UNIT
        return loss, cm.detach(), int(rows.sum())

    def training_step(self, batch, batch_idx):
        hidden = self._generalist_hidden(batch)
        loss, st = self._slow_tokens(batch, hidden)
        B = len(batch["source"])
        scene = self._scene_loss(batch, hidden)
        if scene is not None:
            self.log("train/token_loss", loss, batch_size=B)
            self.log("train/scene_loss", scene[0], batch_size=scene[2])
            self.log("train/scene_offset_cm", scene[1], batch_size=scene[2])
            loss = loss + self.hparams.scene_loss_weight * scene[0]
        elif self.scene_head is not None and self.trainer.world_size > 1:
            # every rank's backward must reach the head's parameters (their gradient collectives)
            loss = loss + 0.0 * sum(p.sum() for p in self.scene_head.parameters())
        self.log("train/loss", loss, prog_bar=True, batch_size=B)
        self.log("train/token_acc", st["correct"].sum() / st["n"].clamp(min=1), prog_bar=True, batch_size=B)
        by_source = defaultdict(list)
        for i, s in enumerate(batch["source"]):
            if st["valid"][i].any():
                by_source[s].append(st["correct"][i].sum() / st["valid"][i].sum())
        for s, v in by_source.items():
            self.log(f"train/{s}/token_acc", torch.stack(v).float().mean().detach(), batch_size=len(v))
        self._batch_keys = list(batch["key"])
        check_finite_loss(loss, self.global_step, self._batch_keys)
        return loss

    def _eval_step(self, batch, prefix: str) -> None:
        """Teacher-forced slow reasoning of every held-out answer (records under ``slow/<source>``)."""
        hidden = self._generalist_hidden(batch)
        loss, st = self._slow_tokens(batch, hidden)
        self.log(f"{prefix}/loss", loss, batch_size=real_count(batch["key"]), sync_dist=True)
        scene = self._scene_loss(batch, hidden)
        if scene is not None:
            self.log(f"{prefix}/scene_loss", scene[0], batch_size=scene[2], sync_dist=True)
            self.log(f"{prefix}/scene_offset_cm", scene[1], batch_size=scene[2], sync_dist=True)
        room = self.hparams.max_val_records - len(self.val_records)
        self.val_records += slow_records(batch, st, self.model.tokenizer, room)

    # ------------------------------------------------------------------ checkpoints

    def _optimized(self) -> list[nn.Parameter]:
        head = [] if self.scene_head is None else list(self.scene_head.parameters())
        return super()._optimized() + head

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        head = {k: v for k, v in checkpoint["state_dict"].items() if k.startswith(SCENE_HEAD)}
        super().on_save_checkpoint(checkpoint)
        checkpoint["state_dict"].update(head)  # for resuming; the backbone loaders read `model.` keys only

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        sd = checkpoint.get("state_dict")
        head = {k: sd.pop(k) for k in [k for k in sd or () if k.startswith(SCENE_HEAD)]}
        if bool(head) != (self.scene_head is not None):
            raise CheckpointError(
                "the checkpoint was trained "
                + ("with" if head else "without")
                + " the auxiliary scene head and this run "
                + ("without" if head else "with")
                + " it: set model.scene_loss_weight as the run that wrote it did"
            )
        super().on_load_checkpoint(checkpoint)
        if head:
            checkpoint["state_dict"].update(head)
