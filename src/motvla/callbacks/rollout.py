"""Closed-loop success-rate validation: runs :func:`motvla.sim.rollout.rollout` during stage 2.

Every ``every_n_validations`` validations (and once at the end of fit), the current EMA policy runs
``num_episodes`` episodes on unseen seeds of ManiSkill; ``rollout/<env>/success_once``,
``success_at_end``, ``errors`` and ``env_steps_per_s`` go to the logger and the first
``video_episodes`` episodes to W&B as videos (with the fast-reasoning text in the caption). Rank 0
runs the rollouts; a missing simulator is reported once and training goes on.
"""

from __future__ import annotations

import warnings
from typing import Any

import lightning as L
import numpy as np

from motvla.sim.demos import EVAL_SEED_START


class RolloutEvaluation(L.Callback):
    def __init__(
        self,
        env_id: str | None = None,
        num_episodes: int = 10,
        seed_start: int = EVAL_SEED_START,
        every_n_validations: int = 1,
        at_fit_end: bool = True,
        max_steps: int | None = None,
        n_action_steps: int | None = None,
        video_episodes: int = 1,
        video_fps: int = 20,
        progress: bool = True,
    ) -> None:
        """
        Args:
            env_id: the task (default: the one the training episodes come from).
            num_episodes: episodes per evaluation (seeds ``seed_start ..``, disjoint from the demos).
            every_n_validations: run on every N-th validation (0: only at the end of fit).
            max_steps: episode length (default: the task's evaluation length).
            n_action_steps: actions executed per chunk (default: the policy's).
        """
        super().__init__()
        self.env_id = env_id
        self.num_episodes = num_episodes
        self.seed_start = seed_start
        self.every = every_n_validations
        self.at_fit_end = at_fit_end
        self.max_steps = max_steps
        self.n_action_steps = n_action_steps
        self.video_episodes = video_episodes
        self.video_fps = video_fps
        self.progress = progress
        self.n_validations = 0
        self.history: list[dict[str, Any]] = []
        self._disabled: str | None = None

    def evaluate(self, trainer: L.Trainer, pl_module) -> dict[str, Any] | None:
        from motvla.model.ema import is_sharded
        from motvla.policy import Policy
        from motvla.sim.env import SimulatorUnavailable
        from motvla.sim.rollout import eval_seeds, format_results, rollout

        if trainer.sanity_checking:
            return None
        weights = None
        if trainer.world_size > 1 and is_sharded(pl_module.expert):
            # ZeRO-3 / FSDP2: the weights are gathered by every process, then rank 0 rolls out alone
            weights = pl_module.ema_weights()
        if self._disabled or not trainer.is_global_zero:
            return None
        env_id = self.env_id or pl_module.meta.get("env_id")
        was_training = pl_module.training
        pl_module.eval()
        try:
            policy = Policy.from_module(pl_module, weights, n_action_steps=self.n_action_steps)
            res = rollout(
                policy,
                env_id,
                eval_seeds(self.num_episodes, self.seed_start),
                max_steps=self.max_steps,
                video_episodes=self.video_episodes,
                progress=self.progress,
            )
        except SimulatorUnavailable as e:
            self._disabled = str(e)
            warnings.warn(f"rollout evaluation disabled: {e}", stacklevel=2)
            return None
        finally:
            pl_module.train(was_training)
        step = trainer.global_step
        metrics = {
            f"rollout/{env_id}/{k}": float(res[k])
            for k in ("success_once", "success_at_end", "errors", "clipped_steps", "env_steps_per_s")
        }
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=step)
            if res["videos"] and hasattr(logger, "log_video"):
                try:
                    captions = [
                        " / ".join(e["reasoning"][:6]) or "-"
                        for e in res["per_episode"][: len(res["videos"])]
                    ]
                    logger.log_video(
                        f"rollout/{env_id}/video",
                        videos=[np.moveaxis(v, -1, 1) for v in res["videos"]],
                        step=step,
                        fps=[self.video_fps] * len(res["videos"]),
                        format=["mp4"] * len(res["videos"]),
                        caption=captions,
                    )
                except Exception as e:  # videos need moviepy; metrics matter more than pictures
                    warnings.warn(f"could not log the rollout video: {e}", stacklevel=2)
        errors = [e for e in res["per_episode"] if e["error"]]
        for e in errors[:3]:
            warnings.warn(f"rollout {env_id} seed {e['seed']}: {e['error']}", stacklevel=2)
        self.history.append({"step": step, **{k: v for k, v in res.items() if k not in ("videos",)}})
        print(f"\n[rollout @ step {step}]\n{format_results([res])}", flush=True)
        return res

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        self.n_validations += 1
        if self.every and self.n_validations % self.every == 0:
            self.evaluate(trainer, pl_module)

    def on_fit_end(self, trainer: L.Trainer, pl_module) -> None:
        if self.at_fit_end and (not self.history or self.history[-1]["step"] != trainer.global_step):
            self.evaluate(trainer, pl_module)
