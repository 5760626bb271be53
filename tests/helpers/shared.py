"""Artifacts many tests read, built once per test run.

A session-scoped fixture is built once per process, and pytest-xdist runs one process per worker: built as such it
would be built once per worker. :func:`build_once` builds under a file lock into a directory every worker of the
run shares (the parent of the workers' own temporary directories), so the first worker to ask builds it and the
others wait for it and read it. A build that failed or was killed leaves no ``.built`` marker and is rebuilt from
scratch. The directory is named by the run's temporary directory, so no run reads another's artifacts.
"""

import os
import shutil
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock


def shared_root(tmp_path_factory) -> Path:
    """The run's directory for artifacts built once: under xdist the parent of the workers' ``popen-gwN``."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    root = base / "shared"
    root.mkdir(exist_ok=True)
    return root


def build_once(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """``<shared root>/<name>``, made by ``build(path)`` the first time any worker of this run asks for it.

    ``build`` writes into the directory it is given, which is where it stays (a checkpoint that records the
    paths of its data keeps valid paths)."""
    root = shared_root(tmp_path_factory)
    out, done = root / name, root / name / ".built"
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir()
            build(out)
            done.touch()
    return out
