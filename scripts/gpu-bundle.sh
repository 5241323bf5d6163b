#!/usr/bin/env bash
# Packs what a GPU machine needs to run cari's GPU tests and benchmarks into .gpu-bundle/
# (ignored; name it in the device tool's `carry`): the device machines have no Rust toolchain,
# no HDF5 and no Vulkan loader, so this carries the stripped `cari` and test binaries, every
# shared library they load beyond glibc, the Vulkan loader, and scripts/gpu-check.sh, which
# runs there (`bash .gpu-bundle/gpu-check.sh`; docs/perf/gpu-check.md).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
B="$ROOT/.gpu-bundle"
STAGE="$(mktemp -d)"
trap 'rm -rf "$STAGE"' EXIT
mkdir -p "$STAGE/bin" "$STAGE/lib"
cargo build --release --locked --features gpu
INT="$(cargo test --release --locked --features gpu --no-run --message-format=json 2>/dev/null \
  | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "integration" and m.get("executable"):
        print(m["executable"])')"
[ -x "$INT" ] || { echo "gpu-bundle: no integration test binary" >&2; exit 1; }
strip -o "$STAGE/bin/cari" target/release/cari
strip -o "$STAGE/bin/integration" "$INT"
for lib in $(ldd target/release/cari "$INT" | awk '/=> \// {print $3}' | sort -u); do
  case "$(basename "$lib")" in
    libc.so*|libm.so*|libpthread.so*|libdl.so*|librt.so*|ld-linux*|libgcc_s.so*|libresolv.so*) ;;
    *) cp -L "$lib" "$STAGE/lib/" ;;
  esac
done
cp -L third_party/lavapipe/usr/lib/x86_64-linux-gnu/libvulkan.so.1 "$STAGE/lib/"
git rev-parse HEAD > "$STAGE/commit"
# Where the tests look for the binary (CARGO_BIN_EXE_cari, fixed at build time).
echo "$ROOT/target/release/cari" > "$STAGE/bin-path"
rm -rf "$B" && mkdir -p "$B"
tar -C "$STAGE" -cJf "$B/bundle.tar.xz" .
cp scripts/gpu-check.sh benches/torch_gpu.py benches/torch_nn.py "$B/"
du -sh "$B" >&2
