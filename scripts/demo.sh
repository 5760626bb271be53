#!/usr/bin/env bash
# The README's main command: sets up the environment, generates the embedded default data on first use
# (cached in data/default/, about 8 minutes), then trains stage 1 (domain-expert SFT) on it on CPU and
# ends by printing the reasoning metrics per source. Extra arguments go to `motvla fit`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
.venv/bin/motvla data default --out data/default
exec .venv/bin/motvla fit --config stages/de_sft.yaml "$@"
