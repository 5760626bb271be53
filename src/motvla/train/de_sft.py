"""Stage 1: domain-expert supervised fine-tuning (the paper's section 3.2).

The generalist and the vision tower are frozen (eval mode, no grad, no optimizer state); the domain
expert and the learnable queries train with the negative log-likelihood of the target tokens at the
query positions (token-wise prediction, pads ignored). ``variant`` selects the paper's ablations:
``generalist`` also fine-tunes the generalist (the forgetting ablation) and ``scratch`` starts from a
randomly initialised generalist.

Batch keys: see :mod:`motvla.data.vqa`. Logged: ``train/loss``, ``train/token_acc``,
``train/<source>/loss``, ``val/loss``, ``val/<source>/token_acc`` (+ BLEU-4 / CIDEr / METEOR from
:class:`motvla.train.callbacks.reasoning_metrics.ReasoningMetrics`).
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from typing import Any, Literal

import lightning as L
import torch
import torch.nn.functional as F

from motvla.core.errors import ConfigError, DataError
from motvla.data.pipeline import is_pad, real_count
from motvla.data.vqa import IGNORE, batch_layout
from motvla.inference.checkpoints import (
    MODEL_SOURCES,
    base_fingerprint,
    build_stage1_backbone,
    check_stage1,
    check_trained_keys,
    is_sharded_build,
    recorded_kind,
    stage1_saved_names,
    stage1_source,
)
from motvla.model import MoTVLA
from motvla.model.config import BackboneOverrides, Preset, overrides_dict
from motvla.model.losses import head_cross_entropy
from motvla.train.freezing import keep_frozen_in_eval, set_trainable
from motvla.train.optim import adamw_warmup_cosine, check_finite_grads, check_finite_loss, offloads_optimizer
from motvla.train.records import fast_records, slow_records
from motvla.train.resume import OPTIMIZER_ARGS, check_resume, schedule_total

Variant = Literal["expert", "generalist", "scratch"]
DEFAULT_TRAINABLE = {
    "expert": ["expert", "queries"],
    "generalist": ["generalist", "expert", "queries"],
    "scratch": ["expert", "queries"],
}


# Resuming with other values of these is applied (see motvla.train.resume): they change neither what was
# trained nor how (validation bookkeeping; the model source's paths, whose content the fingerprint checks).
RESUME_FREE = (
    "max_val_records",
    "predict_max_new_tokens",
    "chunked_loss",
    "activation_checkpointing",
    "generalist_dir",
    "vision_dir",
    "bagel_dir",
    "generalist_ckpt",
    "init_dir",
)
# The optimiser and schedule: free when a checkpoint is tested or predicted from, fixed when training resumes.
TRAINING_ARGS = (*OPTIMIZER_ARGS, "slow_loss_weight")


class DomainExpertSFT(L.LightningModule):
    """Domain-expert SFT over the shared MoTVLA backbone."""

    STAGE = "de_sft"
    """The stage name its checkpoints record (and resume and load by)."""

    def __init__(
        self,
        preset: Preset | None = "debug",
        generalist_dir: str | None = None,
        vision_dir: str | None = None,
        bagel_dir: str | None = None,
        init_dir: str | None = None,
        generalist_ckpt: str | None = None,
        model_overrides: BackboneOverrides | None = None,
        variant: Variant = "expert",
        trainable: list[str] | None = None,
        lora_rank: int = 0,
        lora_alpha: int = 16,
        lr: float = 3e-4,
        weight_decay: float = 0.0,
        betas: tuple[float, float] = (0.9, 0.95),
        warmup_steps: int = 100,
        total_steps: int | None = None,
        min_lr_ratio: float = 0.1,
        slow_loss_weight: float = 0.0,
        init_seed: int = 0,
        max_val_records: int = 2000,
        chunked_loss: bool = True,
        predict_max_new_tokens: int = 32,
        activation_checkpointing: bool = False,
    ) -> None:
        """
        Args:
            preset: random init of a named preset (``debug``, ``small``, ``0.5b``, ``7b``); the weights are a
                function of ``init_seed``. Exactly one of preset / generalist_dir / bagel_dir / init_dir.
            generalist_dir: local HF Qwen2/Qwen2.5 directory.
            vision_dir: local SigLIP directory, the vision tower beside ``generalist_dir`` (its connector is
                randomly initialised; default: none, a text-only model).
            bagel_dir: local BAGEL checkpoint directory.
            init_dir: a directory written by ``MoTVLA.save_pretrained`` (e.g. an exported stage-1 model).
            generalist_ckpt: a stage-0 checkpoint (``motvla fit --config stages/generalist_pretrain.yaml``): its
                trained generalist, the expert mirrored from it.
            model_overrides: MoTVLAConfig fields applied on top (e.g. ``{num_queries: 24}``).
            variant: ``expert`` (the paper), ``generalist`` (also fine-tune the generalist: the forgetting
                ablation) or ``scratch`` (randomly initialised generalist).
            trainable: parts to train (components ``generalist|expert|queries|vision|connector`` or globs over
                parameter names); default by variant. Everything else is frozen.
            lora_rank: > 0 trains LoRA adapters (peft) on the expert's linear layers instead of the expert.
            lora_alpha: the LoRA scaling numerator (peft ``lora_alpha``: updates scaled by alpha / rank).
            lr: AdamW's peak learning rate.
            weight_decay: AdamW's decoupled weight decay, on weight matrices only (biases and norms: none).
            betas: AdamW's (beta1, beta2).
            warmup_steps: optimiser steps of linear warm-up to ``lr``.
            total_steps: the schedule's length in optimiser steps (default: the trainer's ``max_steps``).
            min_lr_ratio: cosine decay after warm-up to ``min_lr_ratio * lr`` at ``total_steps``.
            slow_loss_weight: weight of the next-token loss on ``slow`` samples (generalist dialogue targets);
                only meaningful when the generalist trains (ignored, with a warning, otherwise).
            init_seed: seed the backbone is built under (a preset's weights, a new connector or state token; not
                the LoRA adapters).
            max_val_records: validation predictions kept per run for the metrics callback.
            predict_max_new_tokens: longest slow-reasoning answer ``motvla predict`` generates per sample.
            activation_checkpointing: recompute each trained layer's activations in backward instead of keeping
                them (the same loss and gradients; less memory, one more forward of the trained layers).
            chunked_loss: compute the training loss through the head chunk by chunk over the vocabulary
                (:func:`motvla.model.losses.linear_cross_entropy`: the same loss and gradients without the
                (N, V) logits); False applies ``lm_head`` and ``F.cross_entropy``. A head that is not a plain
                local ``nn.Linear`` (PEFT-wrapped, ZeRO-3 / FSDP-sharded) always takes the plain path.
        """
        super().__init__()
        # A checkpoint holds the trained tensors only (the frozen base is rebuilt from its source): the exact set is
        # checked in on_load_checkpoint, so the strategies' own loads (sharded directories) must not be strict.
        self.strict_loading = False
        self.save_hyperparameters()
        # a plain dict in the checkpoint (named and checked here; the parser already checked a YAML's)
        self.hparams["model_overrides"] = overrides_dict(model_overrides)
        sources = [s for s in MODEL_SOURCES if getattr(self.hparams, s, None)]
        if len(sources) > 1 or (sources and preset not in (None, "debug")):
            raise ConfigError(f"give exactly one model source, got preset={preset!r} and {sources}")
        if not sources and preset is None:
            raise ConfigError(
                "no model source: set preset, generalist_dir, bagel_dir, init_dir or generalist_ckpt"
            )
        if lora_rank < 0:
            raise ConfigError(f"lora_rank must be >= 0, got {lora_rank}")
        self.model: MoTVLA | None = None
        self.val_records: list[dict[str, Any]] = []
        self.trainable_names: list[str] = []
        self.trains_generalist = False
        self.base_hash: str | None = None
        self.built_into_shards = False

    # ------------------------------------------------------------------ model

    def _source(self) -> str:
        return stage1_source(dict(self.hparams))

    def configure_model(self) -> None:
        if self.model is not None:
            return
        hp = self.hparams
        # FSDP2 / ZeRO-3: weight directories load straight into each process's shards
        strategy = self._trainer.strategy if self._trainer is not None else None
        sharding = strategy.sharded_build() if hasattr(strategy, "sharded_build") else None
        model = build_stage1_backbone(dict(hp), sharding=sharding)
        trainable = list(hp.trainable) if hp.trainable is not None else self._default_trainable(model)
        if hp.trainable is None and model.state_encoder is not None:
            trainable.append("state")  # a new part: it trains in every variant
        self._share_settings(model)
        model.activation_checkpointing = hp.activation_checkpointing
        self._set_state_stats(model)
        if hp.lora_rank > 0:  # the adapters (injected by build_stage1_backbone) replace the expert
            trainable = [
                *(t for t in trainable if t != "expert"),
                "*lora_A*",
                "*lora_B*",
                "expert_norm.weight",
            ]
        self.trainable_names = set_trainable(model, trainable)
        self.trains_generalist = any(".gen." in n for n in self.trainable_names)
        if hp.slow_loss_weight > 0 and not self.trains_generalist:
            warnings.warn(
                "slow_loss_weight > 0 is ignored: the generalist is frozen (variant='expert'), so the "
                "next-token loss on slow samples would train nothing.",
                stacklevel=2,
            )
        frozen = [(n, p) for n, p in model.named_parameters() if not p.requires_grad]
        self._frozen = frozen  # for a resume from a checkpoint that recorded a tensor hash (older runs)
        self.base_hash = base_fingerprint(dict(hp), frozen) if hp.variant != "generalist" else None
        # whether the weights went straight into this process's shards (FSDP2 / ZeRO-3 from weight directories)
        self.built_into_shards = sharding is not None and is_sharded_build(model)
        if (
            self._device_mesh is not None and not self.built_into_shards
        ):  # a preset: sharded after the fingerprint
            from motvla.train.strategies import shard_mot

            shard_mot(model, self._device_mesh)
        self.model = model

    def _default_trainable(self, model: MoTVLA) -> list[str]:
        """What trains when ``trainable`` is unset: the variant's parts."""
        return list(DEFAULT_TRAINABLE[self.hparams.variant])

    def _datamodule(self):
        trainer = self._trainer
        return getattr(trainer, "datamodule", None) if trainer is not None else None

    def _set_state_stats(self, model: MoTVLA) -> None:
        """The state token's scaling from the training data (a resumed run then loads the checkpoint's)."""
        dm = self._datamodule()
        if model.state_encoder is None or dm is None:
            return  # without a data module (load_stage1) the checkpoint holds the statistics
        stats = dm.state_stats() if hasattr(dm, "state_stats") else None
        if stats is None:
            raise DataError(
                f"state_dim={model.config.state_dim} but no training source records robot state statistics "
                "(robot VQA manifests carry 'state_stats'); regenerate the robot data with `motvla data maniskill` "
                "or `motvla data default`, or set state_dim to 0."
            )
        model.state_encoder.set_stats(stats)

    def _share_settings(self, model: MoTVLA) -> None:
        """The data module takes what belongs to the model (resolution, image tokens, queries, state width,
        prompt format) from it, and its tokenizer must tokenise prompts as the model's does."""
        dm = self._datamodule()
        if dm is None or not hasattr(dm, "use_backbone"):
            return
        dm.use_backbone(model.config)
        enc = getattr(dm, "encoder", None)
        if enc is not None:  # same format name, but the data's tokenizer (its chat template) may differ
            probe = [{"role": "user", "content": "Your meta task is: check the prompt format."}]
            if enc.prompts.encode(probe).ids != model.prompts.encode(probe).ids:
                raise ConfigError(
                    f"the data's tokenizer (data.tokenizer_dir={dm.hparams.get('tokenizer_dir')!r}) tokenises prompts "
                    f"differently from the model's (prompt format {model.config.prompt_format!r}): another chat "
                    "template or vocabulary; set data.tokenizer_dir to the base's directory."
                )

    def on_fit_start(self) -> None:
        enc = self.model.state_encoder
        if enc is not None and not bool(enc.has_stats):
            raise ConfigError(
                "the state token has no scaling statistics: fit with a data module that has state_stats() (the "
                "VQADataModule over robot VQA shards), or call model.state_encoder.set_stats(...) first."
            )

    def saved_names(self) -> list[str]:
        """What a checkpoint holds: the trained parameters and the state token's scaling (data statistics)."""
        return stage1_saved_names(self.model, self.trainable_names)

    def state_dict(self, *args: Any, **kwargs: Any):
        """The trained tensors only (:meth:`saved_names`), as a checkpoint holds them. The strategies that save
        and load sharded directories (FSDP2's distributed checkpoint) take the module's state dict as what to
        save and what to load: the frozen base is rebuilt from its source, never saved."""
        sd = super().state_dict(*args, **kwargs)
        if self.model is None or args or "destination" in kwargs:  # called as a submodule: leave it whole
            return sd
        prefix = kwargs.get("prefix", "")
        saved = {f"{prefix}model.{n}" for n in self.saved_names()}
        for k in [k for k in sd if k.startswith(f"{prefix}model.") and k not in saved]:
            del sd[k]
        return sd

    def train(self, mode: bool = True):
        super().train(mode)
        if mode and self.model is not None:
            keep_frozen_in_eval(self.model)  # frozen parts stay in eval mode
        return self

    # ------------------------------------------------------------------ steps

    def _fast_loss(self, batch, full_logits: bool = False) -> tuple[torch.Tensor, dict[str, Any]]:
        """Token-wise NLL at the query positions that have a target. The head is applied only there,
        chunked over the vocabulary (the (B, Q, V) logits are the largest tensor of a small model's step),
        unless ``full_logits``: validation decodes every query."""
        out = self.model(
            batch["input_ids"],
            batch_layout(batch),
            batch["pixel_values"],
            with_logits=full_logits,
            state=batch.get("state"),
            has_state=batch.get("has_state"),
        )
        targets = batch["query_targets"]
        valid = targets != IGNORE
        n = valid.sum()
        if full_logits:
            logits = out.logits.float()
            pred = logits.argmax(-1)
            sel_logits = logits[valid]
            tok_loss = F.cross_entropy(sel_logits, targets[valid], reduction="none")
        else:
            pred = torch.full_like(targets, IGNORE)
            tok_loss, pred[valid] = head_cross_entropy(
                self.model.lm_head, out.hidden[valid], targets[valid], self.hparams.chunked_loss
            )
        per_tok = torch.zeros(targets.shape, device=targets.device, dtype=tok_loss.dtype)
        per_tok = per_tok.masked_scatter(valid, tok_loss)
        loss = per_tok.sum() / n.clamp(min=1)
        correct = (pred == targets) & valid
        return loss, {"per_tok": per_tok, "valid": valid, "correct": correct, "pred": pred, "n": n}

    def _generalist_hidden(self, batch) -> torch.Tensor:
        """The generalist's final-norm hidden states over the batch's rows (prompt and, for slow rows, answer)."""
        return self.model.generalist_hidden(batch["input_ids"], batch_layout(batch), batch["pixel_values"])

    def _slow_tokens(self, batch, hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, Any]]:
        """Next-token NLL over the dialogue answer tokens (``labels``) through the generalist alone, and per token
        the argmax (``pred``), whether it is right (``correct``), where there is a target (``valid``), ``n``.
        ``hidden``: the generalist's hidden states of the batch when the caller has them already."""
        labels = batch["labels"]
        if hidden is None:
            hidden = self._generalist_hidden(batch)
        targets = labels[:, 1:]  # position t predicts token t + 1; the head runs only where it is scored
        valid = targets != IGNORE
        tok_loss, pred_sel = head_cross_entropy(
            self.model.lm_head, hidden[:, :-1][valid], targets[valid], self.hparams.chunked_loss
        )
        n = valid.sum()
        pred = torch.full_like(targets, IGNORE)
        pred[valid] = pred_sel
        correct = (pred == targets) & valid
        per_tok = torch.zeros(targets.shape, device=targets.device, dtype=tok_loss.dtype)
        nll = per_tok.masked_scatter(valid, tok_loss.detach()).sum(1)  # per sample: the records' exact figure
        out = {"valid": valid, "correct": correct, "pred": pred, "n": n, "nll": nll}
        return tok_loss.sum() / n.clamp(min=1), out

    def _slow_loss(self, batch) -> torch.Tensor:
        if not (batch["labels"] != IGNORE).any():
            return torch.zeros((), device=batch["labels"].device)
        return self._slow_tokens(batch)[0]

    def training_step(self, batch, batch_idx):
        loss, st = self._fast_loss(batch)
        B = len(batch["source"])
        if self.hparams.slow_loss_weight > 0 and self.trains_generalist:
            slow = self._slow_loss(batch)
            loss = loss + self.hparams.slow_loss_weight * slow
            self.log("train/slow_loss", slow, batch_size=B)
        self.log("train/loss", loss, prog_bar=True, batch_size=B)
        self.log("train/token_acc", st["correct"].sum() / st["n"].clamp(min=1), prog_bar=True, batch_size=B)
        per_sample = st["per_tok"].sum(1) / st["valid"].sum(1).clamp(min=1)
        by_source = defaultdict(list)
        for i, s in enumerate(batch["source"]):
            if st["valid"][i].any():
                by_source[s].append(per_sample[i])
        for s, v in by_source.items():
            self.log(f"train/{s}/loss", torch.stack(v).mean().detach(), batch_size=len(v))
        if st["n"] == 0:  # a batch of slow samples only: nothing for the expert to learn
            if self.trainer.world_size == 1:
                return None
            # with several processes every rank runs the backward pass (its gradient collectives) or the
            # others wait for it: the loss here is zero and so are its gradients
            return loss
        self._batch_keys = list(batch["key"])
        check_finite_loss(loss, self.global_step, self._batch_keys)
        return loss

    def on_before_optimizer_step(self, optimizer) -> None:
        # after backward, before the update: a non-finite gradient stops the run with the weights untouched
        check_finite_grads(self.named_parameters(), self.global_step, getattr(self, "_batch_keys", None))

    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        self._eval_step(batch, "val")

    def test_step(self, batch, batch_idx, dataloader_idx: int = 0):
        """``motvla test``: the held-out split (``data.val``) scored as in validation, logged as ``test/*``
        (the reasoning-metrics callback adds BLEU-4, CIDEr and METEOR)."""
        self._eval_step(batch, "test")

    def _eval_step(self, batch, prefix: str) -> None:
        """Fast reasoning of the fast-mode samples (records under their source) and, where the batch has slow-mode
        samples (dialogue answers, e.g. a val source with ``answer_mode: slow``), the generalist's teacher-forced slow
        reasoning of them (records under ``slow/<source>``)."""
        has_slow = any(m == "slow" for m in batch["mode"])
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1:
            # a sharded forward (FSDP2, ZeRO-3) gathers parameters: every rank runs the slow pass or none does
            flag = torch.tensor(float(has_slow), device=batch["input_ids"].device)
            has_slow = bool(trainer.strategy.reduce(flag, reduce_op="max") > 0)
        if has_slow:
            room = self.hparams.max_val_records - len(self.val_records)
            self.val_records += slow_records(batch, self._slow_tokens(batch)[1], self.model.tokenizer, room)
        # every batch logs the loss (its rows without query targets add nothing), so that every rank logs alike
        loss, st = self._fast_loss(batch, full_logits=True)
        # held-out padding (multi-process) has no targets: it adds nothing to the loss, nor to the weights
        self.log(f"{prefix}/loss", loss, batch_size=real_count(batch["key"]), sync_dist=True)
        texts, _ = self.model.decode_queries(st["pred"])
        room = self.hparams.max_val_records - len(self.val_records)
        self.val_records += fast_records(batch, st, texts, room, images=max(0, 256 - len(self.val_records)))

    def on_validation_epoch_start(self) -> None:
        self.val_records = []

    def on_test_epoch_start(self) -> None:
        self.val_records = []

    @torch.no_grad()
    def predict_step(self, batch, batch_idx, dataloader_idx: int = 0) -> list[dict[str, Any]]:
        """``motvla predict``: fast and slow reasoning on each held-out sample's prompt and images (its earlier
        conversation turns, if any, are not replayed). One record per sample (what the prediction writer puts
        in its JSONL)."""
        m = self.model
        B = len(batch["source"])
        pv = batch["pixel_values"]
        images, start = [], 0
        for n in batch["num_images"].tolist():
            images.append([] if pv is None else list((pv[start : start + n].float() * 0.5 + 0.5).clamp(0, 1)))
            start += n
        fast = m.fast_reason(
            list(batch["prompt"]), images, state=batch.get("state"), has_state=batch.get("has_state")
        )
        slow = m.slow_reason(
            list(batch["prompt"]), images, max_new_tokens=self.hparams.predict_max_new_tokens
        )
        return [
            {
                "key": batch["key"][i],
                "source": batch["source"][i],
                "mode": batch["mode"][i],
                "prompt": batch["prompt"][i],
                "target": batch["answer"][i],
                "fast": fast.text[i].strip(),
                "slow": slow.text[i],
            }
            for i in range(B)
            if not is_pad(batch["key"][i])
        ]

    # ------------------------------------------------------------------ optimisation

    def _optimized(self) -> list[torch.nn.Parameter]:
        """The parameters the optimiser updates."""
        return [p for p in self.model.parameters() if p.requires_grad]

    def configure_optimizers(self):
        hp = self.hparams
        return adamw_warmup_cosine(
            self._optimized(),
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
        # Only what was trained, plus the identity of the frozen base it was trained on.
        trained = set(self.trainable_names)
        saved = set(self.saved_names())
        checkpoint["state_dict"] = {
            k: v for k, v in checkpoint["state_dict"].items() if k.removeprefix("model.") in saved
        }
        checkpoint["motvla"] = {
            "stage": self.STAGE,
            "base_source": self._source(),
            "base_hash": self.base_hash,
            "trainable": sorted(trained),
            "config": self.model.config.to_dict(),
            "schedule_total": schedule_total(self),
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        check_resume(checkpoint, self, self.STAGE, RESUME_FREE, TRAINING_ARGS)
        meta = checkpoint.get("motvla") or {}
        ours = self.base_hash
        if recorded_kind(meta.get("base_hash")) == "tensors" and recorded_kind(ours) == "files":
            # written before bases were fingerprinted from their files: compare the tensors, as it did
            ours = base_fingerprint(dict(self.hparams), self._frozen, "tensors")
        check_stage1(checkpoint.get("motvla"), self.model, ours, self._source(), self.STAGE)
        if "state_dict" not in checkpoint:
            # a sharded directory (DeepSpeed, FSDP2): the strategy loads the trained tensors into their shards
            # itself (not strictly: the frozen base is in none of them); the names it saved are the recorded ones
            check_trained_keys(set(self.trainable_names), set(meta.get("trainable") or ()))
            return
        check_trained_keys({f"model.{n}" for n in self.saved_names()}, set(checkpoint["state_dict"]))
        # The frozen base is rebuilt by configure_model; fill it in so that loading is strict.
        full = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        full.update(checkpoint["state_dict"])
        checkpoint["state_dict"] = full
