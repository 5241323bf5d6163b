#!/usr/bin/env bash
# Runs on a GPU machine from the bundle scripts/gpu-bundle.sh made (`bash .gpu-bundle/gpu-check.sh`):
# the adapter wgpu opens, the GPU kernels' tests, and cari's GPU workloads beside PyTorch's on
# the same device. Results go to $OUT (or /tmp/gpu-check): gpu.txt, devices.json, tests.txt,
# bench.jsonl (torch.err: what PyTorch printed on stderr). STEPS_DIV=N divides every step count (a dry run on lavapipe: STEPS_DIV=100).
set -uo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
O="${OUT:-/tmp/gpu-check}"
mkdir -p "$O"
W="$(mktemp -d)"
tar -C "$W" -xJf "$HERE/bundle.tar.xz" || exit 1
echo "bundle of commit $(cat "$W/commit")" | tee "$O/gpu.txt"
export LD_LIBRARY_PATH="$W/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# The NVIDIA Vulkan driver: the loader's usual places, else the driver mount's file.
if [ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}${VK_ADD_DRIVER_FILES:-}" ] \
   && ! ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json >/dev/null 2>&1; then
  for f in /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json /usr/share/nvidia/vulkan/icd.d/nvidia_icd.json; do
    if [ -f "$f" ]; then export VK_DRIVER_FILES="$f"; break; fi
  done
fi
echo "VK_DRIVER_FILES=${VK_DRIVER_FILES:-} VK_ADD_DRIVER_FILES=${VK_ADD_DRIVER_FILES:-}" | tee -a "$O/gpu.txt"
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv 2>&1 | tee -a "$O/gpu.txt"
"$W/bin/cari" devices 2>&1 | tee "$O/devices.json"
# The tests find the binary where it was built (CARGO_BIN_EXE_cari): put it there.
BUILT="$(cat "$W/bin-path")"
if [ ! -x "$BUILT" ]; then mkdir -p "$(dirname "$BUILT")" && ln -sf "$W/bin/cari" "$BUILT"; fi
"$W/bin/integration" --test-threads 1 unit::nn_gpu 2>&1 | tee "$O/tests.txt"
DIV="${STEPS_DIV:-1}"
: > "$O/bench.jsonl"
# gpu-host: the host's CPU time per recorded step (no PyTorch counterpart).
for spec in gpu-gemm:500 gpu-mlp:3000 gpu-host:2000; do
  w="${spec%%:*}" n=$(( ${spec##*:} / DIV )); [ "$n" -ge 1 ] || n=1
  for rep in 1 2 3; do
    "$W/bin/cari" bench-nn "$w" --steps "$n" 2>&1 | tail -n1 | tee -a "$O/bench.jsonl"
    if [ "$w" != gpu-host ] && python3 -c 'import torch' 2>/dev/null; then
      python3 "$HERE/torch_gpu.py" "$w" "$n" 2>>"$O/torch.err" | tee -a "$O/bench.jsonl"
    fi
  done
done
# A whole learner or model step on the device, three times, each beside the same workload of
# benches/torch_nn.py on CUDA (TORCH_DEVICE=cuda), then cari's CPU workload once for scale:
# beside_torch WORKLOAD STEPS CPU_STEPS.
beside_torch() {
  local n=$(( $2 / DIV )); [ "$n" -ge 1 ] || n=1
  for rep in 1 2 3; do
    "$W/bin/cari" bench-nn "gpu-$1" --steps "$n" 2>&1 | tail -n1 | tee -a "$O/bench.jsonl"
    if python3 -c 'import torch' 2>/dev/null; then
      TORCH_DEVICE=cuda python3 "$HERE/torch_nn.py" "$1" "$n" 1 2>>"$O/torch.err" | tee -a "$O/bench.jsonl"
    fi
  done
  "$W/bin/cari" bench-nn "$1" --steps $(( $3 / DIV + 1 )) 2>&1 | tail -n1 | tee -a "$O/bench.jsonl"
}
# bcq: a whole BCQ step (walker2d widths, sfujim's sizes; PyTorch's eager step).
beside_torch bcq 500 50
# sac: one SAC update (hopper widths, batch 256; behaviour runs with --device gpu).
beside_torch sac 1000 100
# td3bc, iql: the offline learners users reach for beside BCQ (hopper widths, batch 256).
beside_torch td3bc 1000 100
beside_torch iql 1000 100
# ensemble: one epoch of ROMI's 7 x 4x200 ensemble fit (1000 batches, holdout on the host).
beside_torch ensemble 1000 200
# A smoke ROMI cell end to end with every fit on the device, then on the CPU (run from the repo
# root, where pipelines/ is); each stage's wall time is in its manifest, gathered in stages.jsonl.
for dev in gpu cpu; do
  "$W/bin/cari" pipeline --env hopper-medium --method romi --profile smoke --device "$dev" \
    --set "runs_dir=\"$W/runs-$dev\"" > "$O/smoke-$dev.txt" 2>&1
  echo "smoke on $dev: exit $?" | tee -a "$O/gpu.txt"
  find "$W/runs-$dev" -name manifest.json -exec python3 -c 'import json, sys
for f in sys.argv[2:]:
    m = json.load(open(f)); print(json.dumps({"device": sys.argv[1], "stage": m.get("stage"), "wall_s": m.get("wall_s")}))' "$dev" {} + \
    >> "$O/stages.jsonl" 2>/dev/null
done
rm -rf "$W"
