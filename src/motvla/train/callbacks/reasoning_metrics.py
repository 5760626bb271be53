"""Reasoning metrics on held-out shards, per source: BLEU-4, CIDEr, METEOR and token accuracy.

The stage's ``validation_step`` keeps one record per fast-mode sample (prompt, target, prediction, token
counts); this callback scores them at the end of each validation with pycocoevalcap (the paper's metrics
and scales: BLEU-4 and METEOR in [0, 1], CIDEr in [0, 10]), logs ``val/<source>/{bleu4,cider,meteor,token_acc}``
and a W&B table of prompt, target and prediction. It also checks that slow reasoning of the frozen
generalist on a fixed held-out set is unchanged by training (``val/generalist_unchanged``).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import types
import warnings
import weakref
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning as L
import torch

from motvla.core.errors import MissingExtraError

_PR_SET_PDEATHSIG = 1
_patch_lock = threading.Lock()


def _die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has Linux SIGKILL the child when this process dies (``PR_SET_PDEATHSIG``), however
    it dies: a SIGKILL of the trainer, which runs no Python clean-up, must not leave its JVM behind. ``None`` off
    Linux (there :meth:`CaptionScorer.close`, the callback's teardown and exit hooks, and the JVM's end of input
    when its stdin closes remain). The signal comes when the *thread* that started the child ends, so a scorer
    is made in the thread that lives as long as the run (Lightning's callbacks run in the main thread)."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import signal

    prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up here: the forked child only calls it
    parent = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the signal was armed
            os._exit(1)

    return preexec


def start_meteor() -> Any:
    """pycocoevalcap's ``Meteor`` (its own command line, directory and lock), its JVM started so that it dies
    with this process (:func:`_die_with_parent`): ``Meteor.__init__`` runs with its module's ``subprocess``
    replaced by one whose ``Popen`` adds the ``preexec_fn``."""
    from pycocoevalcap.meteor import meteor as module

    preexec = _die_with_parent()
    if preexec is None:
        return module.Meteor()
    shim = types.ModuleType("subprocess")
    shim.__dict__.update(vars(subprocess))
    shim.Popen = lambda *a, **kw: subprocess.Popen(*a, preexec_fn=preexec, **kw)
    with _patch_lock:
        real, module.subprocess = module.subprocess, shim
        try:
            return module.Meteor()
        finally:
            module.subprocess = real


def _stop_meteor(meteor: Any) -> None:
    """Ends a Meteor's JVM (idempotent; also run at interpreter exit and when its scorer is collected)."""
    p = meteor.meteor_p
    with meteor.lock:
        if p.poll() is None:
            with contextlib.suppress(OSError):  # a JVM that died on its own leaves a broken pipe
                p.stdin.close()
            p.kill()
        p.wait()


class CaptionScorer:
    """BLEU-4, CIDEr and METEOR as the COCO-caption pipeline computes them (pycocoevalcap: its Java PTBTokenizer,
    then its scorers; the paper's metrics), one tokenizer run per batch of sources and one METEOR JVM for all
    calls."""

    def __init__(self, meteor: bool = True) -> None:
        try:
            from pycocoevalcap.bleu.bleu import Bleu
            from pycocoevalcap.cider.cider import Cider
            from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer
        except ImportError as e:
            raise MissingExtraError(
                f"reasoning metrics need pycocoevalcap: pip install -e '.[metrics]' ({e})"
            ) from e
        self.tokenizer = PTBTokenizer()
        self.bleu = Bleu(4)
        self.cider = Cider()
        self.meteor = None
        self._stop: weakref.finalize | None = None
        if meteor:
            self.meteor = start_meteor()
            # at exit, or when the scorer is dropped without close(): the JVM goes too
            self._stop = weakref.finalize(self, _stop_meteor, self.meteor)

    def score_sources(
        self, sources: dict[str, tuple[dict[str, str], dict[str, str]]]
    ) -> dict[str, dict[str, float]]:
        """``{source: (targets, predictions)}`` (each ``{sample id: text}``) -> ``{source: {metric: value}}``.

        Every text of every source goes through one PTBTokenizer run (a JVM start costs about a second)."""
        captions = {}
        for src, (targets, predictions) in sources.items():
            for k, v in targets.items():
                captions[("gt", src, k)] = [{"caption": v}]
                captions[("res", src, k)] = [{"caption": predictions[k]}]
        tokens = self.tokenizer.tokenize(captions) if captions else {}
        out = {}
        for src, (targets, _) in sources.items():
            gts = {k: tokens[("gt", src, k)] for k in targets}
            res = {k: tokens[("res", src, k)] for k in targets}
            out[src] = self._score(gts, res)
        return out

    def __call__(self, targets: dict[str, str], predictions: dict[str, str]) -> dict[str, float]:
        """The metrics of one set of targets and predictions (``{sample id: text}`` each)."""
        return self.score_sources({"": (targets, predictions)})[""]

    def _score(self, gts: dict[str, list[str]], res: dict[str, list[str]]) -> dict[str, float]:
        bleu, _ = self.bleu.compute_score(gts, res, verbose=0)
        cider, _ = self.cider.compute_score(gts, res)
        out = {"bleu4": float(bleu[3]), "cider": float(cider)}
        if self.meteor is not None:
            out["meteor"] = float(self.meteor.compute_score(gts, res)[0])
        return out

    def close(self) -> None:
        """Ends the METEOR JVM (idempotent)."""
        if self._stop is not None:
            self._stop()
        self.meteor = None


def format_metrics(metrics: dict[str, float], title: str) -> str:
    """A per-source table of ``val/<source>/<metric>`` values (what the main command ends by printing)."""
    rows: dict[str, dict[str, float]] = defaultdict(dict)
    extra = []
    for k, v in metrics.items():
        parts = k.split("/")
        if len(parts) >= 3:
            rows["/".join(parts[1:-1])][parts[-1]] = v
        else:
            extra.append(f"{k} = {v:g}")
    cols = ["token_acc", "exact_match", "bleu4", "cider", "meteor"]
    lines = [f"[motvla] {title}", f"  {'source':<32}" + "".join(f"{c:>12}" for c in cols)]
    for src in sorted(rows):
        lines.append(f"  {src:<32}" + "".join(f"{rows[src].get(c, float('nan')):>12.3f}" for c in cols))
    lines += [f"  {e}" for e in extra]
    return "\n".join(lines)


def _gather(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every rank's records, in rank order (each rank reaches this once per validation: the held-out split gives
    every rank the same batches; a rank that does not come is reported, not waited for, see :func:`deadline`)."""
    from motvla.train.distributed import deadline

    if torch.distributed.is_available() and torch.distributed.is_initialized():
        parts: list[Any] = [None] * torch.distributed.get_world_size()
        with deadline("the reasoning metrics' gather of validation records"):
            torch.distributed.all_gather_object(parts, records)
        return [r for p in parts for r in p]
    return records


class ReasoningMetrics(L.Callback):
    """Scores the stage's validation records; logs per-source metrics, a W&B table, and the generalist check."""

    def __init__(
        self,
        meteor: bool = True,
        table_rows: int = 32,
        check_generalist: bool = True,
        check_prompts: int = 4,
        check_tokens: int = 8,
    ) -> None:
        """
        Args:
            meteor: compute METEOR (Java; 6-10 s per call, so once per source and validation).
            table_rows: rows of the W&B table of prompt / target / prediction.
            check_generalist: compare slow reasoning of the generalist on ``check_prompts`` held-out prompts
                (``check_tokens`` greedy tokens, and the logits bit for bit) with the outputs before training.
            check_prompts: prompts the generalist check uses, of its 4 fixed ones (every other one with a fixed
                image when the model has a vision tower).
            check_tokens: greedy tokens the generalist check generates per prompt (past EOS too).
        """
        self.meteor = meteor
        self.table_rows = table_rows
        self.check_generalist = check_generalist
        self.check_prompts = check_prompts
        self.check_tokens = check_tokens
        self._reference: dict[str, Any] | None = None
        self._probe_images: list[list[Any]] | None = None
        self._scorer: CaptionScorer | None = None
        self.last: dict[str, float] = {}

    # -------------------------------------------------------------- generalist check

    def _probe(self, pl_module) -> dict[str, Any]:
        model = pl_module.model
        prompts = self._probe_prompts
        was_training = model.training
        model.eval()
        images = self._probe_images
        with torch.no_grad():
            ids, layout, pv = model.encode(prompts, images)
            logits = model.generalist_logits(ids, layout, pv).float().cpu()
            slow = model.slow_reason(prompts, images, max_new_tokens=self.check_tokens, stop_at_eos=False)
        model.train(was_training)
        return {"logits": logits, "tokens": slow.token_ids}

    def on_fit_start(self, trainer, pl_module) -> None:
        if not self.check_generalist:
            return
        prompts = [
            "Describe the scene in detail.",
            "Your meta task is: stack the red cube on top of the green cube.",
            "What colour is the cube?",
            "How many objects are there?",
        ][: self.check_prompts]
        self._probe_images = None
        vision = pl_module.model.config.vision
        if vision is not None:
            # every other prompt sees a fixed image, so a change of the shared vision tower or connector
            # (which the generalist reads too) is caught as well
            from motvla.data.procedural import procedural_sample

            img = procedural_sample(0, split="test", image_size=vision.image_size).images[0]
            prompts = [f"<image> {p}" if i % 2 == 0 else p for i, p in enumerate(prompts)]
            self._probe_images = [[img] if i % 2 == 0 else [] for i in range(len(prompts))]
        self._probe_prompts = prompts
        self._reference = self._probe(pl_module)

    def on_fit_end(self, trainer, pl_module) -> None:
        if trainer.is_global_zero and self.last:
            table = format_metrics(self.last, title=f"reasoning metrics after {trainer.global_step} steps")
            print(table)
            # kept beside the run so that a pipeline (scripts/demo.sh) can show it again at its end
            out = Path(trainer.default_root_dir) / "reasoning_metrics.txt"
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(table + "\n")

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.is_global_zero and self.last and not trainer.sanity_checking:
            print(format_metrics(self.last, title=f"reasoning metrics at step {trainer.global_step}"))

    def teardown(self, trainer, pl_module, stage: str) -> None:
        if self._scorer is not None:
            self._scorer.close()
            self._scorer = None

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        # a failed or interrupted run does not reach teardown: the JVM is ended here
        self.teardown(trainer, pl_module, "exception")

    # -------------------------------------------------------------- metrics

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        self._score(trainer, pl_module, "val")

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        records = self._score(trainer, pl_module, "test")
        if trainer.is_global_zero and self.last:
            print(format_metrics(self.last, title="reasoning metrics on the held-out split (motvla test)"))
            # beside the run, for pipelines (motvla ablate): the metrics, and a digest of every record's prediction
            # per source (two tests with the same digest predicted the same tokens, sample by sample, and, for slow
            # reasoning, with the same summed log-likelihood to the last bit)
            import hashlib
            import json

            from motvla.core.files import write_json_atomic

            digests: dict[str, Any] = defaultdict(hashlib.sha256)
            tokens: dict[str, list[int]] = defaultdict(lambda: [0, 0])
            for r in sorted(records, key=lambda r: (r["source"], r["key"])):
                digests[r["source"]].update(
                    json.dumps([r["key"], r["prediction"], r["correct"], r.get("nll")]).encode()
                )
                tokens[r["source"]][0] += r["correct"]
                tokens[r["source"]][1] += r["total"]
            out = Path(trainer.default_root_dir) / "test_metrics.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(
                out,
                {
                    "metrics": self.last,
                    "records": {k: sum(r["source"] == k for r in records) for k in digests},
                    # [correct, total] target tokens per source: sets can be merged exactly (token accuracy)
                    "tokens": dict(tokens),
                    "prediction_digest": {k: d.hexdigest() for k, d in digests.items()},
                },
            )

    def _score(self, trainer, pl_module, prefix: str) -> list[dict[str, Any]]:
        records = _gather(list(getattr(pl_module, "val_records", [])))
        if trainer.sanity_checking or not records:
            return records
        by_source: dict[str, list[dict]] = defaultdict(list)
        for r in records:
            by_source[r["source"]].append(r)
        metrics: dict[str, float] = {}
        if trainer.is_global_zero:
            for src, rs in sorted(by_source.items()):
                acc = sum(r["correct"] for r in rs) / max(1, sum(r["total"] for r in rs))
                metrics[f"{prefix}/{src}/token_acc"] = acc
                metrics[f"{prefix}/{src}/exact_match"] = sum(
                    r["exact"] if "exact" in r else r["prediction"] == r["target"] for r in rs
                ) / len(rs)
            try:
                if self._scorer is None:
                    self._scorer = CaptionScorer(meteor=self.meteor)
                # no text metric on teacher-forced records: each token is predicted after the true ones, so the
                # decoded "prediction" of a model that copies its input is the target shifted by one, which reads
                # as the target once stripped (BLEU-4 1.0 at token accuracy 0.0)
                scores = self._scorer.score_sources(
                    {
                        src: (
                            {str(i): r["target"] for i, r in enumerate(rs)},
                            {str(i): r["prediction"] for i, r in enumerate(rs)},
                        )
                        for src, rs in by_source.items()
                        if not any(r.get("teacher_forced") for r in rs)
                    }
                )
                for src, per in scores.items():
                    for k, v in per.items():
                        metrics[f"{prefix}/{src}/{k}"] = v
            except Exception as e:  # a missing JRE must not kill a long run; say so instead
                warnings.warn(f"caption metrics failed ({type(e).__name__}: {e})", stacklevel=2)
        if self._reference is not None:
            now = self._probe(pl_module)
            same = (
                torch.equal(now["logits"], self._reference["logits"])
                and now["tokens"] == self._reference["tokens"]
            )
            metrics[f"{prefix}/generalist_unchanged"] = float(same)
            if not getattr(pl_module, "trains_generalist", False) and not same:
                warnings.warn("the frozen generalist's outputs changed during training", stacklevel=2)
        self.last = metrics
        for k, v in metrics.items():
            pl_module.log(k, v, rank_zero_only=True)
        if trainer.is_global_zero:
            self._table(trainer, records)
        return records

    def _table(self, trainer, records: list[dict]) -> None:
        logger = trainer.logger
        if logger is None or not hasattr(logger, "log_table"):
            return
        import wandb

        rows = []
        per_src = defaultdict(int)
        for r in records:
            if per_src[r["source"]] < max(1, self.table_rows // 4):
                per_src[r["source"]] += 1
                img = wandb.Image(r["image"]) if r.get("image") is not None else None
                rows.append([r["source"], img, r["prompt"], r["target"], r["prediction"]])
        logger.log_table(
            key="val/predictions",
            columns=["source", "image", "prompt", "target", "prediction"],
            data=rows[: self.table_rows],
        )
