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
