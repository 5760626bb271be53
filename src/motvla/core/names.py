"""The names every typed surface shares (the stages' YAML schema, every command's options), as ``Literal`` types:
here, not beside what they name (:mod:`motvla.model.config` builds the presets, :mod:`motvla.inference.placement`
resolves the dtypes), so that the command line can name them without importing torch; tests keep each equal to
what it names."""

from __future__ import annotations

from typing import Literal

Preset = Literal["debug", "small", "0.5b", "7b"]
"""The names of :data:`motvla.model.config.PRESETS`."""

DType = Literal["auto", "fp32", "bf16", "fp16", "float32", "bfloat16", "float16"]
"""The precisions a command takes (``float32`` / ``bfloat16`` / ``float16``: the same, spelled as torch does;
``auto``: :func:`motvla.inference.placement.resolve_dtype`)."""

__all__ = ["DType", "Preset"]
