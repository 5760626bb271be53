#!/usr/bin/env bash
# Creates (or refreshes) the project virtual environment in .venv. Idempotent: a stamp holding the hash
# of pyproject.toml skips the install when nothing changed. torch is installed first, on its own, so that
# pip takes the pinned CPU wheel instead of resolving a multi-GB CUDA build for it. With the `sim` extra
# (the default) it also makes CPU rendering work (scripts/setup_sim_system.sh, idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
EXTRAS=${MOTVLA_EXTRAS:-dev,sim,metrics,deepspeed,serve,lerobot,docs}
VENV=${MOTVLA_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.motvla-installed"
want="$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1) $EXTRAS"
case ",$EXTRAS," in *,sim,*) scripts/setup_sim_system.sh ;; esac
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
echo "[setup] installing motvla[$EXTRAS] into $VENV (first run: about a minute)"
"$VENV/bin/python" -m pip install -q --upgrade "pip==26.3" 2>/dev/null || true
# Bytecode is compiled at install (pip's default): where PYTHONDONTWRITEBYTECODE is set (this machine), a module
# without it is compiled again by every process that imports it (measured: --no-compile cut set-up 187 -> 79 s
# and cost the default suite 598 -> 729 s)
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
# requirements.lock pins every transitive dependency to the versions that resolved together here.
"$VENV/bin/python" -m pip install -q -c requirements.lock -e ".[$EXTRAS]"
"$VENV/bin/python" -m pip check
echo "$want" > "$stamp"
