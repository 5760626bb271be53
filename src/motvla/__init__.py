"""motvla: train, evaluate and deploy the MoTVLA vision-language-action model.

The public names load lazily, so that ``motvla --help`` and other light commands start without torch."""

from __future__ import annotations

import importlib
from typing import Any

from motvla import compat

compat.install()  # the module paths of earlier versions (motvla.policy, motvla.stages.*) keep importing

__version__ = "0.1.0"
__all__ = ["CheckpointError", "MoTVLA", "MoTVLAConfig", "VisionConfig", "__version__", "preset"]
_FROM_MODEL = {"CheckpointError", "MoTVLA", "MoTVLAConfig", "VisionConfig", "preset"}


def __getattr__(name: str) -> Any:
    if name in _FROM_MODEL:
        return getattr(importlib.import_module("motvla.model"), name)
    raise AttributeError(f"module 'motvla' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
