#!/usr/bin/env bash
# The main job: every baseline on 100 scenarios of each network; prints the table, writes results/baselines/.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
exec .venv/bin/intersect baselines --scenarios 100 --out results/baselines "$@"
