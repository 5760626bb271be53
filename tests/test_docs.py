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
