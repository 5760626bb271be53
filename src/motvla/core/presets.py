"""The names of the model's size presets, as one ``Literal`` every typed surface uses (the stages' YAML schema,
every command's ``--preset``). Here, not in :mod:`motvla.model.config` (which builds them), so that the command
line can name them without importing transformers; a test keeps the two equal."""

from __future__ import annotations

from typing import Literal

Preset = Literal["debug", "small", "0.5b", "7b"]
"""The names of :data:`motvla.model.config.PRESETS`."""

__all__ = ["Preset"]
