#!/usr/bin/env bash
# The d3rlpy venv (.venv-d3rlpy) for `make bench`'s learner comparison (benches/learners.py):
# d3rlpy 2.8.1 pins gymnasium 1.0.0, so it cannot share the test or bench venv. Idempotent.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="$ROOT/.venv-d3rlpy"
REQS="$ROOT/scripts/requirements-d3rlpy.txt"
STAMP="$VENV/.cari-reqs"
if [ ! -f "$STAMP" ] || ! cmp -s "$REQS" "$STAMP"; then
  echo "[setup-d3rlpy] creating $VENV (PyTorch is a large download)" >&2
  "${PYTHON:-python3}" -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check -r "$REQS"
  cp "$REQS" "$STAMP"
fi
