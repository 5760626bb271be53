"""The module paths of motvla before the packages were laid out by role (0.1.0 up to a38464c), kept importable.

Stage files, scripts and notebooks written for earlier versions name classes by their old paths
(``class_path: motvla.stages.ae_dp.ActionExpertDP``, ``from motvla.policy import Policy``). An import of an old
path returns the module at its new path itself (one module object under two names: ``isinstance`` and
monkeypatching see the same classes), with a :class:`DeprecationWarning` naming the new path. Nothing here is
loaded from the old locations: the old files are gone.

:data:`MOVED` is the whole map; a path under a moved package (``motvla.stages.resume``) follows its package.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType

MOVED: dict[str, str] = {
    "motvla.policy": "motvla.inference.policy",
    "motvla.export": "motvla.inference.export",
    "motvla.commands": "motvla.cli.commands",
    "motvla.data_commands": "motvla.cli.data",
    "motvla.deploy_commands": "motvla.cli.deploy",
    "motvla.config_checks": "motvla.cli.config_checks",
    "motvla.plan": "motvla.train.plan",
    "motvla.strategies": "motvla.train.strategies",
    "motvla.distributed": "motvla.train.distributed",
    "motvla.locks": "motvla.core.files",
    "motvla.ablation": "motvla.experiments.ablation",
    "motvla.manipulation": "motvla.experiments.manipulation",
    "motvla.stages": "motvla.train",
    "motvla.callbacks": "motvla.train.callbacks",
    "motvla.sim.scenes": "motvla.data.scenes",
}
"""Old module path -> new module path (packages map their submodules too)."""


def new_path(name: str) -> str | None:
    """Where the module an old path named lives now, or None if ``name`` was never moved."""
    if name in MOVED:
        return MOVED[name]
    head = name.rpartition(".")[0]
    while head:
        if head in MOVED:
            return f"{MOVED[head]}.{name[len(head) + 1 :]}"
        head = head.rpartition(".")[0]
    return None


class _OldPaths(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old path and hands out the module at its new path (see the module docstring)."""

    def find_spec(self, name: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        new = new_path(name)
        if new is None:
            return None
        real = importlib.util.find_spec(new)  # imports the new path's parents, not the module
        if real is None:
            return None
        return importlib.util.spec_from_loader(
            name, self, is_package=real.submodule_search_locations is not None
        )

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = new_path(spec.name)
        assert new is not None  # find_spec answered for it
        warnings.warn(f"{spec.name} moved to {new}: import it from there", DeprecationWarning, stacklevel=2)
        module = importlib.import_module(new)
        spec.loader_state = module.__spec__  # the module's own spec, put back after import binds this one
        return module

    def exec_module(self, module: ModuleType) -> None:
        # importlib set module.__spec__ to the old path's spec; the module stays what it is under its own name
        own = module.__spec__.loader_state if module.__spec__ is not None else None
        if own is not None:
            module.__spec__ = own


def install() -> None:
    """Puts the finder first: it answers only for old paths, which no file has any more, and it must answer
    before the path finder, which would otherwise load ``motvla/train/ae_dp.py`` a second time as
    ``motvla.stages.ae_dp`` (the old package's ``__path__`` is the new package's)."""
    if not any(isinstance(f, _OldPaths) for f in sys.meta_path):
        sys.meta_path.insert(0, _OldPaths())
