"""What resuming means: the run continues as it was configured, or it does not start.

``--ckpt_path`` restores a run's weights, optimiser and schedule state, which were made by its model arguments.
A resumed run whose model arguments differ from the checkpoint's would train a mixture of the two (Lightning
keeps the optimiser's saved learning rate, the schedule takes the new shape, the saved hyper-parameters would
claim the new values), so it is refused with the list of what differs. The exceptions are arguments that do not
touch what was trained (how validation samples or how many records it keeps) and paths whose content is
checked by fingerprint (the model source, the stage-1 checkpoint): those are applied, with a warning saying so.
Data arguments are the data module's and apply to the batches from here on; a change is named in a warning and
the next checkpoint records the new values. The schedule's length, when it follows ``trainer.max_steps``, is
recorded in the checkpoint; a resume that changes it is named too (the learning rate jumps).

LightningCLI's own resume replaces the command line's model arguments with the checkpoint's before the module
is built (silently, and with another stage's checkpoint it swaps the module class); motvla's CLI turns that
off, so these checks see what the user asked for.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Iterable
from typing import Any

from motvla.core.errors import CheckpointError

STAGE_FILES = {"de_sft": "stages/de_sft.yaml", "ae_dp": "stages/ae_dp.yaml"}
_MISSING = "<unset>"
# Both stages' optimiser and schedule arguments (each stage adds its own training-only ones).
OPTIMIZER_ARGS = ("lr", "weight_decay", "betas", "warmup_steps", "total_steps", "min_lr_ratio")


def allow_project_types() -> None:
    """A trainer without motvla's checkpoint plugin resumes through Lightning's ``torch.load``, which is
    ``weights_only`` by torch's default: allow-list the project's argument types there too (the stages call
    this on import), so a checkpoint of a run set up in Python resumes either way, and nothing else unpickles."""
    import torch

    from motvla.inference.checkpoints import safe_types

    torch.serialization.add_safe_globals(safe_types())


allow_project_types()


def plain(x: Any) -> Any:
    """A value as it compares across a save and a load: dataclasses and mappings as dicts, sequences as lists,
    paths as strings (a checkpoint holds what the command line gave, a module built in Python its objects)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {k: plain(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, dict) or (hasattr(x, "items") and callable(x.items)):
        return {str(k): plain(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return x


def differences(saved: dict[str, Any], current: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(name, saved value, current value)`` for every argument that differs (``_`` keys are Lightning's). An
    argument a checkpoint predates is no difference while it is left unset (None) now."""
    s, c = plain(saved or {}), plain(current or {})
    keys = sorted({*s, *c})
    return [
        (k, s.get(k, _MISSING), c.get(k, _MISSING))
        for k in keys
        if s.get(k, _MISSING) != c.get(k, _MISSING) and not (k not in s and c.get(k) is None)
    ]


def _short(x: Any) -> str:
    r = repr(x)
    return r if len(r) <= 80 else r[:77] + "..."


def _listed(diffs: list[tuple[str, Any, Any]], prefix: str) -> str:
    return "; ".join(f"{prefix}.{k}: {_short(a)} in the checkpoint, {_short(b)} now" for k, a, b in diffs)


def check_stage(checkpoint: dict[str, Any], stage: str) -> None:
    """Raises if the checkpoint was written by the other stage (naming it and the file that resumes it)."""
    theirs = (checkpoint.get("motvla") or {}).get("stage")
    if theirs is not None and theirs != stage:
        raise CheckpointError(
            f"this is a {theirs} checkpoint (`motvla fit --config {STAGE_FILES.get(theirs, theirs)}`), but the run "
            f"is the {stage} stage ({STAGE_FILES.get(stage, stage)}); resume it with its own stage file, or, to "
            "start stage 2 from a stage-1 checkpoint, set model.backbone_ckpt instead of --ckpt_path."
        )


def schedule_total(module: Any) -> int | None:
    """The schedule's length a stage module trains with: ``total_steps``, else the trainer's ``max_steps``
    (recorded in its checkpoints, compared on resume)."""
    trainer = getattr(module, "_trainer", None)
    return module.hparams.total_steps or (trainer.max_steps if trainer is not None else None)


def check_resume(
    checkpoint: dict[str, Any],
    module: Any,
    stage: str,
    free: Iterable[str] = (),
    training_keys: Iterable[str] = (),
) -> None:
    """Refuses to resume ``module`` from ``checkpoint`` when a model argument differs (all listed, with both
    values), except the ``free`` ones, which are applied with a warning. Outside fitting (test / predict /
    validate from a checkpoint) the ``training_keys`` (optimiser and schedule) may differ too: they train
    nothing there. Data arguments that differ are named in a warning (they apply from here on); when fitting,
    so is a changed schedule length (:func:`check_schedule`)."""
    check_stage(checkpoint, stage)
    trainer = getattr(module, "_trainer", None)
    fitting = trainer is not None and trainer.state.fn == "fit"
    diffs = differences(checkpoint.get("hyper_parameters") or {}, dict(module.hparams))
    allowed = set(free) | (set() if fitting else set(training_keys))
    refused = [d for d in diffs if d[0] not in allowed]
    applied = [d for d in diffs if d[0] in allowed]
    if refused:
        raise CheckpointError(
            f"resuming continues the run the checkpoint was written by, with its model arguments, but {len(refused)} "
            f"differ: {_listed(refused, 'model')}. Put them back (the run's config.yaml beside its logs has them), "
            "or start a new run without --ckpt_path to train with the new ones."
        )
    if applied:
        warnings.warn(f"resuming with changed arguments, applied: {_listed(applied, 'model')}", stacklevel=2)
    if fitting:
        check_schedule(checkpoint, schedule_total(module))
    dm = getattr(trainer, "datamodule", None) if trainer is not None else None
    saved_dm = checkpoint.get("datamodule_hyper_parameters")
    if dm is not None and saved_dm is not None and hasattr(dm, "hparams"):
        ddiffs = differences(saved_dm, dict(dm.hparams))
        if ddiffs:
            warnings.warn(
                f"resuming with changed data arguments, applied from here on (the next checkpoint records them): "
                f"{_listed(ddiffs, 'data')}",
                stacklevel=2,
            )


def check_schedule(checkpoint: dict[str, Any], total: int | None) -> None:
    """Names a change of the schedule's length on resume (``total_steps`` unset follows ``trainer.max_steps``)."""
    saved = (checkpoint.get("motvla") or {}).get("schedule_total")
    if saved is not None and total is not None and saved != total:
        warnings.warn(
            f"the learning-rate schedule was {saved} steps long and is now {total} (model.total_steps is unset, so "
            "it follows trainer.max_steps): the cosine decay is stretched from here on and the learning rate "
            "jumps. Set model.total_steps to the run's length to keep one schedule across resumes.",
            stacklevel=2,
        )


def check_same_policy(meta: dict[str, Any], ours: dict[str, Any]) -> None:
    """Stage 2 resumes only the policy it was training: the same expert, statistics, state keys and backbone
    (``meta``: the checkpoint's ``motvla`` section, ``ours``: this run's)."""
    for key in ("action_expert", "normalization", "state_keys"):
        if meta[key] != ours.get(key):
            raise CheckpointError(
                f"the checkpoint's {key} differs from this run's: checkpoint {_short(meta[key])} vs run "
                f"{_short(ours.get(key))}. Resume with the same data and expert options."
            )
    theirs, ours = (meta.get("backbone") or {}), (ours.get("backbone") or {})
    if theirs.get("trained_hash") != ours.get("trained_hash"):
        raise CheckpointError(
            f"the checkpoint was trained on another stage-1 backbone ({theirs.get('path')}, hash "
            f"{str(theirs.get('trained_hash'))[:12]}) than this run uses ({ours.get('path')}, hash "
            f"{str(ours.get('trained_hash'))[:12]}); use the same backbone_ckpt / feature cache."
        )
