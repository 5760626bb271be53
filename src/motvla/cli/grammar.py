"""The command grammar every motvla command shares, built into the parsers (nothing rewrites argv first).

- ``--max-new-tokens`` and ``--max_new_tokens`` are the same option (the ``_`` spelling is the one shown);
- a list option takes its values space-separated, ``--env PickCube-v1 StackCube-v1``, or as one list,
  ``--env [PickCube-v1,StackCube-v1]``; a repeatable one (``plan``'s ``--config``) adds to the list each time;
- a boolean option may stand alone, ``--resize``, meaning ``--resize true``;
- one name per concept: ``--checkpoint`` for anything loadable, ``--episodes`` always a count, ``--shards`` a
  shard directory, ``--json`` printing one JSON object. The spellings of earlier versions (:data:`RENAMED`) are
  still accepted, with a one-line note naming the new one.
"""

from __future__ import annotations

import argparse
import sys

RENAMED: dict[str, dict[str, str]] = {
    "export": {"--ckpt": "--checkpoint"},
    "chat": {"--model": "--checkpoint"},
    "act": {"--json_out": "--json"},
    "data cache-features": {"--ckpt": "--checkpoint", "--episodes": "--shards"},
    "data to-lerobot": {"--episodes": "--shards"},
    "data scenes": {"--episodes": "--shards"},
    "data llava": {"--json": "--annotations"},
}
"""command -> {old option: new option}: the names earlier versions used (they are still accepted, with a note)."""

REPEATABLE: dict[str, set[str]] = {"plan": {"--config"}}
"""command -> list options that add to their list each time they are given."""


class _Forward(argparse.Action):
    """An extra spelling of an option: hands the values to the option's own (typed) action."""

    def __init__(self, option_strings, dest, target=None, note=None, join=False, repeat=False, **kwargs):
        self.target, self.note, self.join, self.repeat = target, note, join, repeat
        kwargs.setdefault("default", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if self.note:
            print(self.note, file=sys.stderr)
        if (
            self.join
        ):  # space-separated values -> one list (a single "[a,b]" is left for the typed action to read)
            values = values[0] if len(values) == 1 and values[0].lstrip().startswith("[") else list(values)
            if self.repeat:
                before = namespace.get(self.target.dest) if hasattr(namespace, "get") else None
                values = [*(before or []), *([values] if isinstance(values, str) else values)]
        elif values is None:  # a boolean given alone
            values = "true"
        self.target(parser, namespace, values, self.target.option_strings[0])


def _typehint(action) -> str:
    return str(getattr(action, "_typehint", "") or "")


def _is_list(hint: str) -> bool:
    """``list[str]``, ``list[str] | None``, ``typing.Optional[list[str]]`` (not ``str | list[str]``: one value)."""
    return hint.startswith(("list[", "typing.Optional[list[", "typing.Union[list["))


def apply(parser, command: str) -> None:
    """Gives ``parser`` (one command's) the shared grammar: ``-`` spellings, space-separated lists, bare booleans,
    repeatable options and the renamed options of :data:`RENAMED`."""
    actions = {o: a for a in list(parser._actions) for o in a.option_strings}
    repeat = REPEATABLE.get(command, set())
    for option, action in actions.items():
        if not option.startswith("--") or option in ("--help", "--print_config"):
            continue
        if option == "--config" and option not in repeat:  # a YAML file of the command's arguments
            continue
        hint = _typehint(action)
        forward = None
        if _is_list(hint):
            forward = _Forward(
                [option], action.dest, target=action, join=True, repeat=option in repeat, nargs="+"
            )
        elif hint in ("<class 'bool'>", "bool", "typing.Optional[bool]", "Optional[bool]"):
            forward = _Forward([option], action.dest, target=action, nargs="?")
        if forward is not None:
            forward.help, forward.metavar = action.help, action.metavar
            parser._option_string_actions[option] = forward
        dashed = option.replace("_", "-")
        if dashed != option and dashed not in parser._option_string_actions:
            parser._option_string_actions[dashed] = parser._option_string_actions[option]
    for old, new in RENAMED.get(command, {}).items():
        target = parser._option_string_actions.get(new)
        if target is None:
            raise AssertionError(f"RENAMED names {new} for `motvla {command}`, which has no such option")
        target = getattr(target, "target", None) or target
        kind = parser._option_string_actions[new]
        note = f"motvla {command}: note: {old} is now {new} (the old name still works for now)"
        alias = _Forward(
            [old],
            argparse.SUPPRESS,
            target=target,
            note=note,
            join=getattr(kind, "join", False),
            nargs=kind.nargs,
            help=argparse.SUPPRESS,
        )
        parser._option_string_actions[old] = alias
        parser._option_string_actions[old.replace("_", "-")] = alias
