"""Checks on a parsed ``motvla fit|validate|test|predict`` configuration, before anything is built from it.

omegaconf resolves the interpolations of a YAML file (``${oc.env:DATA_DIR}``) and reports the ones it cannot
resolve, but a value given on the command line is taken as it is typed: ``--trainer.default_root_dir
'${oc.env:RUNS}/x'`` reached the trainer as that text and made a directory literally named ``${oc.env:RUNS}``.
:func:`check_unresolved` refuses any ``${...}`` left in the parsed configuration, naming the key and the
variable.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Any

from omegaconf.errors import OmegaConfBaseException

from motvla.core.hardware import native_bf16

_INTERPOLATION = re.compile(r"\$\{([^{}]*)\}")


class UnresolvedInterpolation(ValueError, OmegaConfBaseException):
    """A ``${...}`` left in the parsed configuration. It is an ``OmegaConfBaseException`` too, so the CLI reports
    it as it reports the interpolations omegaconf itself cannot resolve (one line, exit code 2)."""


def _leaves(value: Any, key: str) -> list[tuple[str, str]]:
    if isinstance(value, Mapping):
        return [leaf for k, v in value.items() for leaf in _leaves(v, f"{key}.{k}" if key else str(k))]
    if isinstance(value, list | tuple):
        return [leaf for i, v in enumerate(value) for leaf in _leaves(v, f"{key}[{i}]")]
    return [(key, value)] if isinstance(value, str) else []


def _advice(expr: str) -> str:
    resolver, _, arg = expr.partition(":")
    if resolver.strip() in ("oc.env", "env"):
        var = arg.split(",")[0].strip()
        if var and var not in os.environ:
            return f"the environment variable {var} is not set: set it (export {var}=...) or pass the value itself"
        return (
            "a value given on the command line is not interpolated: pass the value itself (e.g. "
            f'"${var}", which the shell expands) or put the interpolation into the YAML file'
        )
    return "pass the value itself, or put the interpolation into the YAML file (where omegaconf resolves it)"


def check_unresolved(config: Mapping[str, Any], where: str | None = None) -> None:
    """Raises :class:`UnresolvedInterpolation` for the first string value of ``config`` (nested dicts and lists,
    e.g. ``LightningCLI``'s ``self.config.as_dict()``) that still holds ``${...}``, naming its dotted key, the
    interpolation and what to do; every other key with one is listed too. ``where`` (e.g. a file) prefixes it."""
    found = [(k, m.group(1)) for k, v in _leaves(config, "") for m in [_INTERPOLATION.search(v)] if m]
    if not found:
        return
    key, expr = found[0]
    others = f" (also in {[k for k, _ in found[1:]]})" if len(found) > 1 else ""
    raise UnresolvedInterpolation(
        f"{where + ': ' if where else ''}{key} holds the unresolved interpolation ${{{expr}}}{others}: "
        f"{_advice(expr)}. Nothing was run."
    )


def cpu_precision(trainer: dict) -> str | None:
    """The precision to use instead of a bf16 one when the run is on a CPU without native bf16
    (:func:`native_bf16`), else None. ``trainer`` is the trainer's configuration."""
    import torch

    precision = str(trainer.get("precision") or "")
    accelerator = str(trainer.get("accelerator") or "auto")
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if not precision.startswith("bf16") or not on_cpu:
        return None
    return "32-true" if native_bf16() is False else None
