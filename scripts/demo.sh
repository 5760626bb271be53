#!/usr/bin/env bash
# The README's main command: sets up the environment, then runs the main job on the embedded default
# (debug preset, CPU, nothing downloaded).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/motvla demo "$@"
