"""The package layout's rules that are not import contracts (those are in pyproject.toml's [tool.importlinter],
checked by `lint-imports` in scripts/test.sh, and shown to fail here on a bad import): files stay small enough to
read, private names stay in their module, every package says what it is for and what it may import."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "motvla"
MAX_LINES = 500
"""The issue's bound (#34): past it a module holds two things; every file under it today."""


def _py(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py") if "fixtures" not in p.parts)


def test_no_file_is_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in _py("src", "benchmarks", "tests") if (n := len(p.read_text().splitlines())) > MAX_LINES}  # fmt: skip
    assert not long, f"split these (one role per module): {long}"


def _first_party(module: str) -> bool:
    return module.split(".")[0] in ("motvla", "tests", "helpers", "benchmarks") or module.startswith("test_")


def private_imports(path: Path) -> list[str]:
    """``from motvla.x import _y`` and ``module._y`` on an imported first-party module: a private name used
    outside the module that defines it."""
    tree = ast.parse(path.read_text())
    modules, bad = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and _first_party(node.module):
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: from {node.module} import {a.name}")
                else:
                    modules.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            modules.update((a.asname or a.name).split(".")[0] for a in node.names if _first_party(a.name))
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and isinstance(node.value, ast.Name)
            and node.value.id in modules
            and node.value.id
            != "motvla"  # motvla.__version__-style dunders aside, nothing private is read there
        ):
            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value.id}.{node.attr}")
    return bad


def test_no_private_name_is_imported_across_modules():
    bad = [b for p in _py("src", "benchmarks", "tests") for b in private_imports(p)]
    assert not bad, "make these public (and document them) or keep them in their module:\n" + "\n".join(bad)


def test_the_private_name_check_sees_both_forms(tmp_path):
    f = tmp_path / "x.py"
    f.write_text(
        "from motvla.model.weights import _names\nfrom motvla.model import loading\nloading._save(1)\n"
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys.modules[__name__], "ROOT", tmp_path)
        assert len(private_imports(f)) == 2


@pytest.mark.parametrize("package", sorted(p.parent.name for p in SRC.glob("*/__init__.py")))
def test_every_package_says_what_it_is_for_and_what_it_may_import(package):
    doc = ast.get_docstring(ast.parse((SRC / package / "__init__.py").read_text())) or ""
    assert len(doc) > 80 and "may import" in doc.lower(), f"motvla.{package}'s docstring: {doc!r}"


def test_an_import_against_the_layout_breaks_a_contract(tmp_path):
    """The contracts are live: the same check on a copy of the package with one bad import (the model importing
    the training stages) fails and names the contract; the clean copy passes."""
    lint = Path(sys.executable).with_name("lint-imports")
    if not lint.exists():
        pytest.skip("import-linter is not installed (the dev extra)")
    shutil.copytree(SRC, tmp_path / "src" / "motvla", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")

    def run():
        env = {"PYTHONPATH": str(tmp_path / "src"), "PATH": str(lint.parent)}
        return subprocess.run(
            [str(lint), "--no-cache"], cwd=tmp_path, env=env, capture_output=True, text=True
        )

    clean = run()
    assert clean.returncode == 0, clean.stdout[-2000:]
    bad = tmp_path / "src" / "motvla" / "model" / "masks.py"
    bad.write_text(bad.read_text() + "\n\ndef _bad():\n    from motvla.train import de_sft  # noqa: F401\n")
    broken = run()
    assert broken.returncode != 0
    assert "the model imports no other motvla package (core aside) BROKEN" in broken.stdout
