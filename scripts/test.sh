#!/usr/bin/env bash
# The test suite; it runs real SUMO through libsumo.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
exec .venv/bin/python -m pytest "$@"
