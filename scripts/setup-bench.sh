#!/usr/bin/env bash
# Bench-only venv (.venv-bench): the test venv's packages plus PyTorch. Idempotent.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="$ROOT/.venv-bench"
STAMP="$VENV/.cari-reqs"
cat "$ROOT/scripts/requirements-test.txt" "$ROOT/scripts/requirements-bench.txt" > "$ROOT/.bench-reqs.tmp"
if [ ! -f "$STAMP" ] || ! cmp -s "$ROOT/.bench-reqs.tmp" "$STAMP"; then
  echo "[setup-bench] creating $VENV (PyTorch is a large download)" >&2
  "${PYTHON:-python3}" -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check -r "$ROOT/.bench-reqs.tmp"
  cp "$ROOT/.bench-reqs.tmp" "$STAMP"
fi
rm -f "$ROOT/.bench-reqs.tmp"
