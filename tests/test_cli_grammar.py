"""One command grammar (#34): every command, ``plan`` included, parsed by the one typed parser; ``-`` and ``_``
spellings, space-separated lists and bare booleans built into it (no argv rewriting); the names of earlier versions
accepted with a note; only motvla's own errors printed as one line, anything else keeps its traceback."""

from __future__ import annotations

import pytest

from motvla.cli import commands_map, main, parser
from motvla.cli.grammar import RENAMED
from motvla.core.errors import ConfigError


def parse(argv: list[str]):
    """The parsed arguments of the command in ``argv`` (``data <kind>`` two levels down)."""
    ns = parser().parse_args(argv)
    return ns[argv[0]][argv[1]] if argv[0] == "data" else ns[argv[0]]


def test_plan_is_a_command_of_the_one_parser_with_repeatable_configs():
    assert "plan" in commands_map()
    a = parse(["plan", "--config", "stages/de_sft.yaml", "--config", "configs/strategy/fsdp2.yaml", "--json"])
    assert a.config == ["stages/de_sft.yaml", "configs/strategy/fsdp2.yaml"] and a.json is True
    assert parse(["plan", "--config", "s.yaml", "f.yaml", "--gpu-memory", "40GB"]).config == [
        "s.yaml",
        "f.yaml",
    ]
    assert parse(["plan", "--config", "s.yaml", "--gpu_memory", "40GB"]).gpu_memory == "40GB"


def test_dashes_lists_and_bare_booleans_are_parsed_not_rewritten():
    a = parse(["evaluate", "x.ckpt", "--env", "PickCube-v1", "StackCube-v1", "--seed-start", "7", "--steer"])
    assert a.env == ["PickCube-v1", "StackCube-v1"] and a.seed_start == 7 and a.steer is True
    b = parse(
        ["evaluate", "x.ckpt", "--env", "[PickCube-v1, StackCube-v1]", "--steer", "false", "--episodes", "3"]
    )
    assert b.env == ["PickCube-v1", "StackCube-v1"] and b.steer is False and b.episodes == 3
    assert parse(["evaluate", "x.ckpt", "--env", "PickCube-v1"]).env == ["PickCube-v1"]


@pytest.mark.parametrize(
    ("argv", "dest", "note"),
    [
        (["export", "--ckpt", "a.ckpt", "--out", "o"], "checkpoint", "--ckpt is now --checkpoint"),
        (["chat", "--model", "m"], "checkpoint", "--model is now --checkpoint"),
        (
            ["data", "cache-features", "--ckpt", "a", "--episodes", "e", "--out", "o"],
            "shards",
            "--episodes is now --shards",
        ),
        (["data", "to-lerobot", "--episodes", "e", "--out", "o"], "shards", "--episodes is now --shards"),
        (["act", "--checkpoint", "a", "--json_out", "true"], "json", "--json_out is now --json"),
    ],
)
def test_earlier_spellings_still_parse_with_a_note(argv, dest, note, capsys):
    a = parse(argv)
    assert a[dest] not in (None, False), a
    err = capsys.readouterr().err
    assert note in err and "(the old name still works for now)" in err, err


def test_every_renamed_option_names_an_option_that_exists():
    parser()  # grammar.apply refuses a RENAMED entry whose new name its command lacks
    assert set(RENAMED) <= {
        "export",
        "chat",
        "act",
        "data cache-features",
        "data to-lerobot",
        "data scenes",
        "data llava",
    }


def _raising(error: BaseException):
    def command() -> None:
        """A command that fails."""
        raise error

    return {"boom": (command, False)}


def test_only_motvla_errors_print_as_one_line(monkeypatch, capsys):
    import motvla.cli as cli

    monkeypatch.setattr(cli, "commands_map", lambda: _raising(ConfigError("--x must be > 0, got -1")))
    with pytest.raises(SystemExit) as e:
        main(["boom"])
    assert e.value.code == 2 and capsys.readouterr().err == "motvla boom: error: --x must be > 0, got -1\n"
    # a builtin error is a bug, not a user's mistake: its traceback is kept (it was one line until #34)
    for bug in (ValueError("internal"), KeyError("k"), FileNotFoundError("f")):
        monkeypatch.setattr(cli, "commands_map", lambda bug=bug: _raising(bug))
        with pytest.raises(type(bug)):
            main(["boom"])
