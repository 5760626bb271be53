#!/usr/bin/env bash
# The README's test command: sets up the environment, checks lint, format and the import rules, runs the default test
# suite. Extra arguments go to pytest (e.g. `scripts/test.sh -m slow`, `scripts/test.sh tests/test_mot.py`).
# Tests run on MOTVLA_TEST_WORKERS pytest-xdist workers (default 2, one per core here; 0 runs them in this
# process), one compute thread each (tests/conftest.py); tests marked with the same `xdist_group` run on one worker.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/lint-imports --no-cache  # the package layout's import rules (pyproject.toml [tool.importlinter])
exec .venv/bin/python -m pytest -n "${MOTVLA_TEST_WORKERS:-2}" --dist loadgroup "$@"
