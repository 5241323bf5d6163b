#!/usr/bin/env bash
# `make bench`: every benchmark side by side with its reference, in one run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-bench.sh
bash scripts/setup-d3rlpy.sh
.venv/bin/python benches/bench.py "$@"
