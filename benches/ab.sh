#!/usr/bin/env bash
# Two cari builds and PyTorch on the same nn workloads, interleaved, best of N: how a change is
# measured on a machine whose speed drifts by ±10–15 % (BENCHMARKS.md).
# usage: benches/ab.sh OLD_CARI NEW_CARI "bcq:100 cvae:150 td3bc:300" "1 2" 3
#   (workload:steps as `cari bench-nn`; PyTorch from .venv-bench, `make bench` sets it up)
set -euo pipefail
cd "$(dirname "$0")/.."
old=$1 new=$2 workloads=$3 threads=$4 rounds=$5
py=${PY:-.venv-bench/bin/python}
sps() { python3 -c "import json,sys; print(json.loads(sys.stdin.read().strip().splitlines()[-1])['steps_per_s'])"; }
best() { python3 -c "import sys; print(max(float(x) for x in sys.argv[1:]))" "$@"; }
for wl in $workloads; do
  w=${wl%%:*} s=${wl##*:}
  for t in $threads; do
    o=() n=() p=()
    for _ in $(seq "$rounds"); do
      o+=("$("$old" -q --threads "$t" bench-nn "$w" --steps "$s" | sps)")
      n+=("$("$new" -q --threads "$t" bench-nn "$w" --steps "$s" | sps)")
      p+=("$("$py" benches/torch_nn.py "$w" "$s" "$t" 2>/dev/null | sps)")
    done
    bo=$(best "${o[@]}") bn=$(best "${n[@]}") bp=$(best "${p[@]}")
    python3 -c "o,n,p=$bo,$bn,$bp; print(f'$w threads=$t old={o:.1f} new={n:.1f} torch={p:.1f} new/old={n/o:.2f} old/torch={o/p:.2f} new/torch={n/p:.2f}')"
  done
done
