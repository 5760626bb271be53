#!/usr/bin/env bash
# The README's main command: sets up the environment, generates the embedded default data on first use
# (cached in data/default/), then runs the main job on it (debug preset, CPU, nothing downloaded).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/motvla data default --out data/default
exec .venv/bin/motvla demo "$@"
