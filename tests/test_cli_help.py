"""Every option of motvla's command line has help text (#34).

The parsers are jsonargparse's over typed functions and classes: each option's help is the matching entry of the
docstring's Google-style ``Args:`` section (a function's docstring; a class's ``__init__`` or class docstring). An
option left out of it, or documented under a misspelt or combined name (``a, b: ...``), shows no help. The walk
covers every ``motvla <command>`` (:func:`motvla.cli.commands_map`, the ``data`` kinds and ``plan`` included)
and every motvla class a YAML file of ``stages/``, ``configs/`` or ``callbacks/`` names by
``class_path:``. Nothing is built: parsers only.
"""

from __future__ import annotations

import importlib
import inspect
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import yaml
from jsonargparse import ArgumentParser

from motvla.cli import commands_map

ROOT = Path(__file__).resolve().parents[1]
YAML_DIRS = ("stages", "configs", "callbacks")
IGNORED = {"help", "config", "print_config", "__path__"}
"""Options every parser has (or that say nothing of the command): not the commands' own."""


def missing_help(parser) -> list[str]:
    """The options of ``parser`` (jsonargparse or argparse) whose help is empty."""
    return [a.dest for a in parser._actions if a.dest not in IGNORED and not (a.help or "").strip()]


def function_options_without_help(fn: Callable, positional: bool = False) -> list[str]:
    p = ArgumentParser()
    p.add_function_arguments(fn, as_positional=positional)
    return missing_help(p)


def declared_by(cls: type, name: str) -> type | None:
    """The class in ``cls``'s MRO whose own ``__init__`` names parameter ``name``."""
    for c in cls.__mro__:
        init = c.__dict__.get("__init__")
        if init is not None and name in inspect.signature(init).parameters:
            return c
    return None


def inherited_from_elsewhere(cls: type, name: str) -> bool:
    """An option that ``cls`` passes on (``**kwargs``) to a class of another package (Lightning's strategies):
    jsonargparse takes its help from the docstrings of the class that declares it only, so ``cls`` cannot give it
    one (motvla's strategies say what those options are in their class docstrings)."""
    owner = declared_by(cls, name)
    return owner is not None and owner.__module__.split(".")[0] != cls.__module__.split(".")[0]


def class_options_without_help(cls: type) -> list[str]:
    p = ArgumentParser()
    p.add_class_arguments(cls, fail_untyped=False)
    return [n for n in missing_help(p) if not inherited_from_elsewhere(cls, n)]


def commands(specs: dict, prefix: str = "") -> Iterator[tuple[str, Callable, bool]]:
    """(``data stats``-style name, function, positional?) of every command, nested groups included."""
    for name, spec in specs.items():
        if name == "_help":
            continue
        if isinstance(spec, dict):
            yield from commands(spec, f"{prefix}{name} ")
        else:
            fn, positional = spec
            yield f"{prefix}{name}", fn, positional


def class_paths(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "class_path" and isinstance(v, str):
                yield v
            else:
                yield from class_paths(v)
    elif isinstance(node, list):
        for v in node:
            yield from class_paths(v)


def resolve(path: str) -> Any:
    """The object a dotted ``class_path`` names; an old module path (:mod:`motvla.compat`) resolves too."""
    parts = path.split(".")
    for i in range(len(parts) - 1, 0, -1):
        module = ".".join(parts[:i])
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # an old path says where it moved
                obj = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name is not None and (module == e.name or module.startswith(e.name + ".")):
                continue  # the path goes on with attributes
            raise
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(f"no module in class_path {path!r}")


def yaml_classes() -> dict[str, type]:
    """``class_path`` -> class for every motvla class named in the YAML files, each class once."""
    found: dict[str, type] = {}
    for d in YAML_DIRS:
        for f in sorted((ROOT / d).rglob("*.yaml")):
            for path in class_paths(yaml.safe_load(f.read_text())):
                if path.startswith("motvla.") and path not in found:
                    cls = resolve(path)
                    if cls not in found.values():
                        found[path] = cls
    return found


def test_every_option_has_help():
    classes = yaml_classes()
    assert classes, f"no motvla class_path found under {YAML_DIRS}"
    missing = [f"{name}: {o}" for name, fn, pos in commands(commands_map()) for o in function_options_without_help(fn, pos)]  # fmt: skip
    missing += [f"{path}: {o}" for path, cls in classes.items() for o in class_options_without_help(cls)]
    assert not missing, (
        "options without help text (add them to the docstring's Args: section, one `name: ...` entry each):\n"
        + "\n".join(missing)
    )


def _throwaway(documented: int = 0, forgotten: int = 0, misspelt: int = 0) -> None:
    """A command with options the walker must flag.

    Args:
        documented: has its help.
        mispelt: documents an option that does not exist.
    """


class _Throwaway:
    def __init__(self, documented: int = 0, forgotten: int = 0) -> None:
        """
        Args:
            documented: has its help.
        """


def test_walker_reports_undocumented_options():
    assert function_options_without_help(_throwaway) == ["forgotten", "misspelt"]
    assert function_options_without_help(_throwaway, positional=True) == ["forgotten", "misspelt"]
    assert class_options_without_help(_Throwaway) == ["forgotten"]
    # the walk reaches the nested `data` kinds
    assert {"data stats", "data inspect", "serve", "plan"} <= {
        name for name, _, _ in commands(commands_map())
    }
