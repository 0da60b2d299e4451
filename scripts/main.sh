#!/usr/bin/env bash
# The main job: experiments/quick.yaml end to end (dataset, Decision Transformers, every table);
# prints the summary, writes results/quick/.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
exec .venv/bin/intersect run experiments/quick.yaml "$@"
