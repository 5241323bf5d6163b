#!/usr/bin/env bash
# Idempotent, pinned, checksummed setup for a fresh machine (DESIGN.md §3).
#  - Debian libhdf5-dev + pkg-config (hdf5-metno links the system HDF5 1.10.8)
#  - libmujoco.so.3.17.0 from the PyPI wheel mujoco==3.17.0 -> third_party/mujoco-3.17.0/lib
#  - hopper.xml / walker2d.xml (+ LICENSE) from the gymnasium 1.4.0 wheel -> third_party/gymnasium-assets
#  - a venv (.venv) with the Python packages the tests use to check our files.
#  - Debian slurm-wlm + munge for the real-Slurm test (a one-node cluster the test starts).
# Nothing here downloads outside the package registries.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
TP="$ROOT/third_party"
MJ_VER=3.17.0
MJ_WHL_SHA=d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874
MJ_LIB_SHA=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
GYM_VER=1.4.0
GYM_WHL_SHA=1cb947c59e7c72d8eabb2c2274c00cd20948e69f8452a9ef4092223be24fdf0e
PY="${PYTHON:-python3}"

log() { printf '[setup] %s\n' "$*" >&2; }
# apt needs root: sudo where we are not.
SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"

# 1. System packages (only when missing), in one `apt-get update` and one install: a fresh CI
# machine needs all of them, and each update re-downloads the package lists.
APT_UPDATED=0
apt_update() { [ "$APT_UPDATED" = 1 ] || { $SUDO apt-get update -qq && APT_UPDATED=1; }; }
apt_install() { DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "$@" >/dev/null; }
REQUIRED=() OPTIONAL=()
pkg-config --exists hdf5 2>/dev/null || REQUIRED+=(libhdf5-dev pkg-config)
# The report's PNG plots rasterise text with a TrueType font (DejaVu Sans; SVGs need none).
[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || [ -n "${CARI_FONT:-}" ] || OPTIONAL+=(fonts-dejavu-core)
# The real-Slurm test (tests/slurm.rs) runs a one-node cluster on localhost: Debian's Slurm
# 22.05 daemons and munge for its authentication (started by the test, not by systemd).
# Skipped with CARI_NO_SLURM=1; without them that test says it was skipped.
if [ "${CARI_NO_SLURM:-0}" != 1 ] && { ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; }; then
  OPTIONAL+=(slurm-wlm munge)
fi
if [ ${#REQUIRED[@]} -gt 0 ] || [ ${#OPTIONAL[@]} -gt 0 ]; then
  log "installing ${REQUIRED[*]} ${OPTIONAL[*]} (apt)"
  apt_update
  # Together first; if that fails, the required ones alone, so an optional package that cannot
  # be had only costs its test or the PNGs.
  if ! apt_install "${REQUIRED[@]}" "${OPTIONAL[@]}"; then
    [ ${#REQUIRED[@]} -eq 0 ] || apt_install "${REQUIRED[@]}"
    for p in "${OPTIONAL[@]}"; do apt_install "$p" || log "$p not installed: its test or the PNG plots will be skipped"; done
  fi
fi

fetch_wheel() { # name==ver sha extra-pip-args... -> prints path
  local spec="$1" sha="$2"; shift 2
  local dir="$TP/wheels"; mkdir -p "$dir"
  local name="${spec%%==*}" ver="${spec##*==}"
  local whl; whl="$(ls "$dir"/"$name"-"$ver"-*.whl 2>/dev/null | head -n1 || true)"
  if [ -z "$whl" ]; then
    log "downloading $spec"
    "$PY" -m pip download --no-deps --only-binary=:all: "$@" "$spec" -d "$dir" -q
    whl="$(ls "$dir"/"$name"-"$ver"-*.whl | head -n1)"
  fi
  echo "$sha  $whl" | sha256sum -c --quiet - >&2 || { log "checksum mismatch: $whl"; rm -f "$whl"; exit 1; }
  echo "$whl"
}

# 2. MuJoCo shared library.
MJ="$TP/mujoco-$MJ_VER"
if [ ! -f "$MJ/lib/libmujoco.so.$MJ_VER" ]; then
  WHL="$(fetch_wheel "mujoco==$MJ_VER" "$MJ_WHL_SHA" --python-version 3.11 --implementation cp --abi cp311 --platform manylinux_2_28_x86_64)"
  mkdir -p "$MJ/lib"
  "$PY" - "$WHL" "$MJ" "$MJ_VER" <<'PY'
import os, sys, zipfile
whl, dest, ver = sys.argv[1:]
with zipfile.ZipFile(whl) as z:
    for n in z.namelist():
        if n == f"mujoco/libmujoco.so.{ver}":
            open(os.path.join(dest, "lib", os.path.basename(n)), "wb").write(z.read(n))
        elif n.endswith("licenses/LICENSE"):
            open(os.path.join(dest, "LICENSE"), "wb").write(z.read(n))
PY
fi
echo "$MJ_LIB_SHA  $MJ/lib/libmujoco.so.$MJ_VER" | sha256sum -c --quiet -
ln -sfn "libmujoco.so.$MJ_VER" "$MJ/lib/libmujoco.so"

# 3. Model XMLs (gymnasium 1.4.0, MIT).
ASSETS="$TP/gymnasium-assets"
if [ ! -f "$ASSETS/walker2d.xml" ] || [ ! -f "$ASSETS/hopper.xml" ]; then
  WHL="$(fetch_wheel "gymnasium==$GYM_VER" "$GYM_WHL_SHA")"
  mkdir -p "$ASSETS"
  "$PY" - "$WHL" "$ASSETS" <<'PY'
import os, sys, zipfile
whl, dest = sys.argv[1:]
want = {"gymnasium/envs/mujoco/assets/hopper.xml": "hopper.xml",
        "gymnasium/envs/mujoco/assets/walker2d.xml": "walker2d.xml"}
with zipfile.ZipFile(whl) as z:
    for n in z.namelist():
        if n in want:
            open(os.path.join(dest, want[n]), "wb").write(z.read(n))
        elif n.endswith(".dist-info/licenses/LICENSE") or n.endswith(".dist-info/LICENSE"):
            open(os.path.join(dest, "LICENSE"), "wb").write(z.read(n))
PY
fi

# 4. Test venv (pinned). Skipped with CARI_NO_VENV=1 (a user who only wants the binary).
if [ "${CARI_NO_VENV:-0}" != 1 ]; then
  VENV="$ROOT/.venv"
  STAMP="$VENV/.cari-reqs"
  REQS="$ROOT/scripts/requirements-test.txt"
  if [ ! -f "$STAMP" ] || ! cmp -s "$REQS" "$STAMP"; then
    log "creating test venv $VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/pip" install -q --disable-pip-version-check -r "$REQS"
    cp "$REQS" "$STAMP"
  fi
fi
# 5. Mesa's lavapipe, a Vulkan device on the CPU, for the GPU kernels' tests (`--features gpu`;
# docs/perf/lavapipe.md): two pinned Debian bookworm packages unpacked under third_party/lavapipe
# (no root, nothing installed system-wide), its ICD file pointed at the unpacked driver. The
# Makefile adds it to the Vulkan loader's drivers (VK_ADD_DRIVER_FILES), beside any real GPU's.
# Skipped with CARI_NO_GPU_TEST=1, which makes the GPU tests say they were skipped.
LVP="$TP/lavapipe"
LVP_DEBS=(
  "libvulkan1=1.3.239.0-1 622f28b807ba55a1f5ad1622ff83aa2c5b11fedbec074850e04c10a8f28b43d3"
  "mesa-vulkan-drivers=22.3.6-1+deb12u2 21f9ecf52886c88247d8ef92b635b8f670ab01fd7813c98f8200220aa138f4da"
)
unpack_lavapipe() {
  rm -rf "$LVP.tmp" && mkdir -p "$LVP.tmp/debs"
  local entry spec sha deb
  for entry in "${LVP_DEBS[@]}"; do
    spec="${entry%% *}" sha="${entry##* }"
    if ! (cd "$LVP.tmp/debs" && apt-get download -qq "$spec" 2>/dev/null); then
      apt_update || return 1
      (cd "$LVP.tmp/debs" && apt-get download -qq "$spec") || { log "apt-get download $spec failed"; return 1; }
    fi
    deb="$(ls "$LVP.tmp/debs/${spec%%=*}"_*.deb)"
    echo "$sha  $deb" | sha256sum -c --quiet - || { log "checksum mismatch: $deb"; return 1; }
    dpkg-deb -x "$deb" "$LVP.tmp" || return 1
  done
  local lib="$LVP/usr/lib/x86_64-linux-gnu/libvulkan_lvp.so"
  sed "s#\"library_path\": *\"[^\"]*\"#\"library_path\": \"$lib\"#" \
    "$LVP.tmp/usr/share/vulkan/icd.d/lvp_icd.x86_64.json" > "$LVP.tmp/lvp_icd.json" || return 1
  local missing
  missing="$(LD_LIBRARY_PATH="$LVP.tmp/usr/lib/x86_64-linux-gnu" ldd "$LVP.tmp/usr/lib/x86_64-linux-gnu/libvulkan_lvp.so" | grep 'not found' || true)"
  [ -z "$missing" ] || { log "lavapipe needs libraries this machine lacks (apt-get install libllvm15):"; echo "$missing" >&2; return 1; }
  rm -rf "$LVP.tmp/debs" "$LVP" && mv "$LVP.tmp" "$LVP"
}
# The pipeline needs none of this: without it only the GPU tests fail (saying why), so a machine
# where it cannot be had still sets up; CARI_NO_GPU_TEST=1 then skips those tests.
if [ "${CARI_NO_GPU_TEST:-0}" != 1 ] && [ ! -f "$LVP/lvp_icd.json" ]; then
  log "unpacking lavapipe (Debian libvulkan1 + mesa-vulkan-drivers) into $LVP"
  unpack_lavapipe || { rm -rf "$LVP.tmp"; log "no lavapipe: the GPU tests will fail unless CARI_NO_GPU_TEST=1"; }
fi

log "ok"
