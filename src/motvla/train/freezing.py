"""Which parameters a stage trains: explicit, and loud when a pattern matches nothing."""

from __future__ import annotations

import fnmatch

from torch import nn

from motvla.core.errors import ConfigError
from motvla.model import MoTVLA
from motvla.model.backbone import COMPONENTS as GROUPS


def set_trainable(model: MoTVLA, trainable: list[str]) -> list[str]:
    """Makes exactly the parameters named by ``trainable`` require grad; returns their names.

    Each entry is a component (``generalist``, ``expert``, ``queries``, ``vision``, ``connector``, ``state``) or a
    glob over parameter names (``layers.*.exp.mlp.*``). An entry that matches nothing raises, so a typo
    never silently trains nothing (or everything). Modules with no trainable parameter are put in eval
    mode; call :func:`keep_frozen_in_eval` after every ``model.train()``.
    """
    groups = model.parameter_groups()
    names = [n for n, _ in model.named_parameters()]
    chosen: set[str] = set()
    for entry in trainable:
        hit = set(groups[entry]) if entry in groups else {n for n in names if fnmatch.fnmatchcase(n, entry)}
        if not hit:
            raise ConfigError(
                f"trainable entry {entry!r} matches no parameter; use one of {list(GROUPS)} or a glob over "
                f"parameter names such as 'layers.*.exp.*' (e.g. {names[:3]})."
            )
        chosen |= hit
    for n, p in model.named_parameters():
        p.requires_grad_(n in chosen)
    keep_frozen_in_eval(model)
    return sorted(chosen)


def keep_frozen_in_eval(model: nn.Module) -> None:
    """Puts every submodule whose parameters are all frozen into eval mode (dropout off, no BN updates)."""
    for m in model.modules():
        params = list(m.parameters(recurse=True))
        if params and not any(p.requires_grad for p in params):
            m.eval()
