"""Stage 0: generalist pre-training for small backbones (``motvla fit --config stages/generalist_pretrain.yaml``).

The paper starts from a pre-trained generalist (BAGEL) and names pre-training a small one as future work. This stage
trains the generalist side of the shared MoTVLA backbone (language model, vision tower, connector) autoregressively:
next-token loss on the answers of general data (the procedural shapes VQA, robot-scene descriptions), each answer
as dialogue after its prompt. The domain expert and the queries are untouched (frozen, never in the loss), and
the robot motion-step labels, which are the domain expert's targets, are refused as data.

Its checkpoint holds the trained generalist side; stage 1 starts from it with ``model.generalist_ckpt`` (the expert
mirrored from the trained generalist, the base fingerprinted from its tensors). The module is the stage-1 module
with another objective, so it shares the backbone, the data format, the strategies and the checkpoint conventions.
"""

from __future__ import annotations

from collections import defaultdict

import torch

from motvla.data.pipeline import real_count
from motvla.model.backbone import COMPONENTS, EXPERT_SIDE, component_of
from motvla.model.config import BackboneOverrides, Preset
from motvla.stages.de_sft import DomainExpertSFT
from motvla.stages.optim import check_finite_loss

GENERALIST_SIDE = [c for c in COMPONENTS if c not in EXPERT_SIDE]
"""What stage 0 trains by default: everything but the expert's side (expert, queries, state token)."""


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
    ) -> None:
        """
        Args:
            preset, generalist_dir, vision_dir, bagel_dir, init_dir, model_overrides, init_seed: the model source, as
                in stage 1 (a preset from scratch, or continued pre-training of a local Qwen2.5 / BAGEL).
            trainable: parts to train; default the generalist side the model has (``generalist``, ``vision``,
                ``connector``). The expert's side (``expert``, ``queries``, ``state``, ``.exp.`` parameters) is refused.
            lr, weight_decay, betas, warmup_steps, total_steps, min_lr_ratio: AdamW with warm-up and cosine decay.
        """
        expert_side = [t for t in trainable or () if t in EXPERT_SIDE or ".exp." in t]
        if expert_side:
            raise ValueError(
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

    def _default_trainable(self, model) -> list[str]:
        """The generalist side this model has (a Qwen2 directory without SigLIP has no vision tower)."""
        groups = model.parameter_groups()
        return [g for g in GENERALIST_SIDE if groups[g]]

    def configure_model(self) -> None:
        if self.model is not None:
            return
        self._check_data()
        super().configure_model()
        on_expert_side = [n for n in self.trainable_names if component_of(n) in EXPERT_SIDE]
        if on_expert_side:  # a glob the constructor could not tell (e.g. "layers.*")
            raise ValueError(
                f"stage 0 trains the generalist side only; model.trainable selects the domain expert's "
                f"{on_expert_side[:5]}: narrow it to the generalist's parameters."
            )

    def _check_data(self) -> None:
        dm = self._datamodule()
        if dm is None:
            return
        mode = getattr(dm, "hparams", {}).get("answer_mode")
        if mode != "slow":
            raise ValueError(
                f"stage 0 trains on answers as dialogue: set data.answer_mode: slow (it is {mode!r}); "
                "stages/generalist_pretrain.yaml sets it."
            )
        # held-out motion steps are allowed: scoring the generalist's slow reasoning of them measures what it was
        # never taught (the paper's generalist-only row)
        motion = dm.motion_step_sources(held_out=False) if hasattr(dm, "motion_step_sources") else []
        if motion:
            raise ValueError(
                f"stage 0 never trains on robot motion steps (the domain expert's labels), but these training sources "
                f"hold them: {motion}. Use general data only (data/default/shapes, data/default/maniskill/*/scenes)."
            )

    # ------------------------------------------------------------------ steps

    def training_step(self, batch, batch_idx):
        loss, st = self._slow_tokens(batch)
        B = len(batch["source"])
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
        loss, st = self._slow_tokens(batch)
        self.log(f"{prefix}/loss", loss, batch_size=real_count(batch["key"]), sync_dist=True)
        self._slow_records(batch, st)
