"""Closed-loop success-rate validation: runs :func:`motvla.sim.rollout.rollout` during stage 2.

Every ``every_n_validations`` validations (and once at the end of fit), the current EMA policy runs
``num_episodes`` episodes on unseen seeds of ManiSkill; ``rollout/<env>/success_once``,
``success_at_end``, ``errors`` and ``env_steps_per_s`` go to the logger and the first
``video_episodes`` episodes to W&B as videos (with the fast-reasoning text in the caption). Each evaluation
is also appended to ``<default_root_dir>/rollout_curve[_<tag>].jsonl`` (step, success rates with Wilson
intervals), which a resumed run keeps adding to, and at the end of fit drawn as ``rollout_curve[_<tag>].png``:
success against training step. Two instances with different ``tag`` s (e.g. ``train`` with
``training_seeds: true, seed_start: 0``, the demos' own seeds, and the default unseen seeds) give both curves. Rank 0 runs the rollouts; a missing
simulator is reported once and training goes on.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from motvla.core.errors import ConfigError
from motvla.sim.demos import EVAL_SEED_START
from motvla.sim.rollout import eval_seeds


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
        tag: str | None = None,
        training_seeds: bool = False,
    ) -> None:
        """
        Args:
            env_id: the task (default: the one the training episodes come from).
            num_episodes: episodes per evaluation (seeds ``seed_start ..``, disjoint from the demos).
            seed_start: the first seed (default 1,000,000, the first unseen one; with ``training_seeds`` one below
                it, e.g. 0).
            every_n_validations: run on every N-th validation (0: only at the end of fit).
            at_fit_end: also evaluate once at the end of fit (unless the last evaluation was at the final step).
            max_steps: episode length (default: the task's evaluation length).
            n_action_steps: actions executed per chunk (default: the policy's).
            video_episodes: the first N episodes are recorded and logged as videos (0: none).
            video_fps: the logged videos' frame rate (frames per second).
            progress: show a progress bar over the episodes.
            training_seeds: play the demos' own seeds (``seed_start`` from 0: the training scenes, a correctness
                check) instead of unseen ones.
            tag: names this instance's metrics (``rollout/<env>/<tag>/...``) and curve files, so that two
                instances (e.g. the training seeds and unseen ones) do not overwrite each other.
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
        self.last_policy: dict[str, str] | None = None
        """Where the last rollout's policy acted (``{"expert": "cpu torch.bfloat16", "backbone": ...}``)."""
        if tag is not None and (not tag or not tag.replace("_", "").replace("-", "").isalnum()):
            raise ConfigError(
                f"tag must be letters, digits, '-' or '_' (it names metrics and files), got {tag!r}"
            )
        self.tag = tag
        self.training_seeds = training_seeds
        eval_seeds(num_episodes, seed_start, training_seeds)  # a bad range is named now, not after training
        self.n_validations = 0
        self.history: list[dict[str, Any]] = []
        self._disabled: str | None = None

    def evaluate(self, trainer: L.Trainer, pl_module) -> dict[str, Any] | list[dict[str, Any]] | None:
        from motvla.inference.policy import Policy
        from motvla.model.ema import is_sharded
        from motvla.sim.env import SimulatorUnavailable
        from motvla.sim.rollout import rollout

        if trainer.sanity_checking:
            return None
        weights = None
        if trainer.world_size > 1 and is_sharded(pl_module.expert):
            # ZeRO-3 / FSDP2: the weights are gathered by every process, then rank 0 rolls out alone
            weights = pl_module.ema_weights()
        if self._disabled or not trainer.is_global_zero:
            return None
        # the task (default: the training episodes'; a multitask policy's: each of its tasks in turn)
        env_ids = [self.env_id] if self.env_id else (pl_module.spec.task_env_ids() or [pl_module.spec.env_id])
        was_training = pl_module.training
        pl_module.eval()
        policy = None
        results = []
        try:
            policy = Policy.from_module(
                pl_module,
                weights,
                place=rollout_placement(trainer, pl_module),
                n_action_steps=self.n_action_steps,
            )
            for env_id in env_ids:
                results.append(
                    rollout(
                        policy,
                        env_id,
                        eval_seeds(self.num_episodes, self.seed_start, self.training_seeds),
                        max_steps=self.max_steps,
                        video_episodes=self.video_episodes,
                        progress=self.progress,
                    )
                )
        except SimulatorUnavailable as e:
            self._disabled = str(e)
            warnings.warn(f"rollout evaluation disabled: {e}", stacklevel=2)
            return None
        finally:
            pl_module.train(was_training)
            self.last_policy = _describe(policy)
            del policy  # its expert copy (and a reloaded sharded backbone) is freed before training goes on
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
        for env_id, res in zip(env_ids, results, strict=True):
            self._report(trainer, env_id, res)
        return results[0] if len(results) == 1 else results

    def _report(self, trainer: L.Trainer, env_id: str, res: dict[str, Any]) -> None:
        """One task's rollout: its metrics and videos to every logger, its row of the curve, its table printed."""
        from motvla.sim.rollout import format_results

        step = trainer.global_step
        prefix = f"rollout/{env_id}" + (f"/{self.tag}" if self.tag else "")
        metrics = {
            f"{prefix}/{k}": float(res[k])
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
                        f"{prefix}/video",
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
        self._append_curve(trainer, env_id, step, res)
        print(
            f"\n[rollout @ step {step}{' ' + self.tag if self.tag else ''}]\n{format_results([res])}",
            flush=True,
        )

    def curve_path(self, trainer: L.Trainer) -> Path:
        return Path(trainer.default_root_dir) / f"rollout_curve{'_' + self.tag if self.tag else ''}.jsonl"

    def _append_curve(self, trainer: L.Trainer, env_id: str, step: int, res: dict[str, Any]) -> None:
        from motvla.sim.intervals import wilson

        n = len(res["per_episode"])
        row: dict[str, Any] = {"step": step, "env_id": env_id, "episodes": n, "tag": self.tag}
        for k in ("success_once", "success_at_end"):
            row[k] = float(res[k])
            row[f"{k}_ci"] = list(wilson(round(res[k] * n), n))
        path = self.curve_path(trainer)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as f:  # one line per evaluation: a resumed run adds to it
            f.write(json.dumps(row) + "\n")

    def plot_curve(self, trainer: L.Trainer) -> Path | None:
        """``rollout_curve[_<tag>].png`` from the curve file: success_once (with its interval) and success_at_end
        against training step. None when there is nothing to draw or no matplotlib."""
        path = self.curve_path(trainer)
        if not path.exists():
            return None
        rows: dict[tuple[str, int], dict[str, Any]] = {
            (r.get("env_id", ""), r["step"]): r for r in map(json.loads, path.read_text().splitlines()) if r
        }  # a rerun step: last
        by_env: dict[str, list[dict[str, Any]]] = {}
        for key in sorted(rows):
            by_env.setdefault(key[0], []).append(rows[key])
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return None
        fig, ax = plt.subplots(figsize=(6, 3.5))
        many = len(by_env) > 1  # a multitask policy: one pair of curves per task
        for env, env_rows in by_env.items():
            steps = [r["step"] for r in env_rows]
            label = f"{env} " if many else ""
            line = ax.plot(steps, [r["success_once"] for r in env_rows], "o-", label=f"{label}success_once")[
                0
            ]
            ax.fill_between(steps, [r["success_once_ci"][0] for r in env_rows],
                            [r["success_once_ci"][1] for r in env_rows], alpha=0.2, color=line.get_color())  # fmt: skip
            ax.plot(steps, [r["success_at_end"] for r in env_rows], "s--", color=line.get_color(),
                    label=f"{label}success_at_end")  # fmt: skip
        last = next(iter(by_env.values()))[-1]
        ax.set(
            xlabel="training step",
            ylabel="success",
            ylim=(0, 1),
            title=f"{', '.join(by_env)} ({self.tag or 'unseen seeds'}, {last['episodes']} episodes)",
        )
        ax.legend()
        fig.tight_layout()
        out = path.with_suffix(".png")
        fig.savefig(out, dpi=100)
        plt.close(fig)
        return out

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        self.n_validations += 1
        if self.every and self.n_validations % self.every == 0:
            self.evaluate(trainer, pl_module)

    def on_fit_end(self, trainer: L.Trainer, pl_module) -> None:
        if self.at_fit_end and (not self.history or self.history[-1]["step"] != trainer.global_step):
            self.evaluate(trainer, pl_module)
        if trainer.is_global_zero and self.history:
            self.plot_curve(trainer)


def rollout_placement(trainer: L.Trainer, pl_module):
    """Where the rollout's policy acts: the training module's device, in the run's precision (``bf16-mixed``:
    bf16), not rank 0's CPU in fp32."""
    from motvla.inference.placement import Placement, precision_dtype

    return Placement(pl_module.device, precision_dtype(trainer.precision))


def _describe(policy) -> dict[str, str] | None:
    """Where the last rollout's policy acted (read by tests and shown nowhere else)."""
    if policy is None:
        return None
    out = {"expert": f"{policy.device} {policy.dtype}"}
    if policy.backbone is not None:
        p = next(policy.backbone.parameters())
        out["backbone"] = f"{p.device} {p.dtype}"
    return out
