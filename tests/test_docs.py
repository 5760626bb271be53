"""The READMEs describe what exists: every file they name is there, every stage / callback YAML is named."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
REPO_DIRS = ("stages/", "callbacks/", "configs/", "benchmarks/", "scripts/", "src/", "tests/", "docs/")
FILE = re.compile(r"`((?:[\w.-]+/)*[\w.-]+\.(?:yaml|py|sh|md|json))(?:::\w+)?`")


def _named(readme: Path) -> set[str]:
    return set(FILE.findall(readme.read_text()))


@pytest.mark.parametrize(
    "readme", ["README.md", "configs/README.md", "callbacks/README.md", "stages/README.md"]
)
def test_files_a_readme_names_exist(readme):
    base = (ROOT / readme).parent
    missing = []
    for name in sorted(_named(ROOT / readme)):
        # The top-level README also names run outputs and the files of model directories: check its repo paths.
        if readme == "README.md" and not name.startswith(REPO_DIRS):
            continue
        if not ((base / name).exists() or (ROOT / name).exists()):
            missing.append(name)
    assert not missing, f"{readme} names files that do not exist: {missing}"


@pytest.mark.parametrize("folder", ["stages", "callbacks", "configs"])
def test_every_yaml_is_described(folder):
    named = {Path(n).name for n in _named(ROOT / folder / "README.md")}
    undocumented = [p.name for p in sorted((ROOT / folder).rglob("*.yaml")) if p.name not in named]
    assert not undocumented, f"{folder}/README.md does not describe {undocumented}"


@pytest.mark.parametrize("page", sorted(p.name for p in (ROOT / "docs").glob("*.md")))
def test_files_a_docs_page_names_exist(page):
    missing = [
        n for n in sorted(_named(ROOT / "docs" / page)) if n.startswith(REPO_DIRS) and not (ROOT / n).exists()
    ]
    assert not missing, f"docs/{page} names files that do not exist: {missing}"


def test_the_docs_site_builds_strictly(tmp_path):
    """`mkdocs build --strict`: every page in the nav, every link and anchor resolves, and the API reference's
    modules are found (mkdocstrings reads the docstrings from src/ without importing anything)."""
    import shutil
    import subprocess
    import sys

    mkdocs = Path(sys.executable).with_name("mkdocs")
    if not mkdocs.exists() and shutil.which("mkdocs") is None:
        pytest.skip("the docs extra is not installed (pip install -e '.[docs]')")
    r = subprocess.run([str(mkdocs if mkdocs.exists() else "mkdocs"), "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, env={**__import__("os").environ, "NO_MKDOCS_2_WARNING": "1"})  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (tmp_path / "site" / "reference" / "index.html").is_file()


# ---------------------------------------------------------------------- the commands the pages quote


def quoted_commands(text: str) -> list[str]:
    """Every ``motvla ...`` command a page quotes: inline code, and code-block lines (joined over trailing ``\\``
    and over indented continuation lines)."""
    import re

    out = [m.group(1) for m in re.finditer(r"`(motvla [^`]+)`", text)]
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, re.S):
        lines, cur = [], ""
        for line in block.splitlines():
            stripped = line.split(" #")[0].rstrip()
            if cur and (cur.endswith("\\") or line.startswith((" ", "\t"))):
                cur = cur.rstrip("\\").rstrip() + " " + stripped.strip()
                continue
            if cur:
                lines.append(cur)
            cur = stripped.strip()
        lines.append(cur)
        out += [c for c in lines if c.startswith(("motvla ", ".venv/bin/motvla "))]
    return [c.removeprefix(".venv/bin/") for c in out]


def _options(fn) -> set[str]:
    import inspect

    return {n for n in inspect.signature(fn).parameters} | {"config", "print_config", "help"}


def command_problems(cmd: str) -> list[str]:
    """What a quoted command names that the CLI does not have: the command (and ``data`` kind), and every
    ``--option`` (``-`` and ``_`` spellings alike). Placeholders (``CKPT``, ``[...]``, ``<stage>``) are not options."""
    from motvla.cli import LIGHTNING_SUBCOMMANDS, commands_map

    words = cmd.replace("[", " ").replace("]", " ").replace("|", " ").split()[1:]
    if not words or words[0].startswith(("-", "<")) or "/" in words[0] or words[0].endswith(":"):
        return []  # `motvla --help`, `motvla <command> --help`, `motvla reason/evaluate`, an error line
    specs = commands_map()
    name = words[0]
    if name in LIGHTNING_SUBCOMMANDS:
        top = {"config", "print_config", "ckpt_path", "help", "trainer", "model", "data", "seed_everything", "optimizer", "lr_scheduler"}  # fmt: skip
        bad = [w for w in words if w.startswith("--") and w[2:].split("=")[0].split(".")[0] not in top]
        return [f"{cmd}: {name} has no option {b}" for b in bad]
    if name not in specs:
        return [f"{cmd}: no command {name!r}"]
    elif isinstance(specs[name], dict):
        kinds = [w for w in words[1:] if not w.startswith("-")]
        if not kinds or kinds[0] == "...":
            return []
        if kinds[0] not in specs[name]:
            return [f"{cmd}: no `motvla {name} {kinds[0]}`"]
        allowed = _options(specs[name][kinds[0]][0])
    else:
        allowed = _options(specs[name][0])
    opts = [w[2:].split("=")[0].replace("-", "_") for w in words if w.startswith("--")]
    return [f"{cmd}: `motvla {name}` has no option --{o}" for o in opts if o and o not in allowed]


def test_every_quoted_command_names_commands_and_options_that_exist():
    """A renamed command or option cannot leave a stale quotation behind in the README or the docs."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "stages" / "README.md",
             ROOT / "configs" / "README.md", ROOT / "callbacks" / "README.md"]  # fmt: skip
    quoted = [(p.name, c) for p in pages for c in quoted_commands(p.read_text())]
    assert len(quoted) > 100  # the pages quote about 190 commands: the extraction found them
    problems = [f"{page}: {pr}" for page, c in quoted for pr in command_problems(c)]
    assert not problems, "\n".join(problems)


def test_the_command_check_sees_a_stale_name():
    assert command_problems("motvla evaluate CKPT --episodes 5") == []
    assert command_problems("motvla evaluate CKPT --episode 5")  # a renamed option
    assert command_problems("motvla evalute CKPT")  # a renamed command
    assert command_problems("motvla data cache-feature --out x")  # a renamed data kind
    # the spellings of earlier versions still run (with a note), but the pages quote only the current names
    assert command_problems("motvla export --ckpt x.ckpt --out y")
    assert command_problems("motvla export --checkpoint x.ckpt --out y") == []
    assert command_problems("motvla plan --config stages/de_sft.yaml --gpus 8 --gpu-memory 80GB --json") == []
    assert command_problems("motvla fit --config stages/de_sft.yaml --trainer.devices 8") == []
