#!/usr/bin/env bash
# One-time machine set-up for the SALT workspace. Safe to run any number of times.
#  - Debian packages: HDF5 (datasets), fontconfig/freetype + a font (plots), pkg-config, procps
#    (ps and pgrep, which the paper run's job scripts use to find and stop their job).
#  - MuJoCo 3.17.0 shared library, taken from the PyPI wheel mujoco==3.17.0 and checked by sha256,
#    into third_party/mujoco (ignored by git). .cargo/config.toml and each crate's build.rs point
#    the linker and the run path at it, so `cargo build` / `cargo test` need no exported variables.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

MUJOCO_VERSION=3.17.0
MUJOCO_SO_SHA256=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
MUJOCO_DIR="$root/third_party/mujoco"
APT_PACKAGES=(libhdf5-dev pkg-config libfontconfig1-dev libfreetype6-dev fonts-dejavu-core unzip procps)

log() { printf '[setup] %s\n' "$*"; }

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  log "installing Debian packages: ${missing[*]}"
  sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -q --no-install-recommends "${missing[@]}"
else
  log "Debian packages present"
fi

so="$MUJOCO_DIR/libmujoco.so.$MUJOCO_VERSION"
if [ -f "$so" ] && echo "$MUJOCO_SO_SHA256  $so" | sha256sum -c --quiet - 2>/dev/null; then
  log "MuJoCo $MUJOCO_VERSION present in $MUJOCO_DIR"
else
  log "fetching libmujoco.so.$MUJOCO_VERSION from the PyPI wheel mujoco==$MUJOCO_VERSION"
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  python3 -m pip download --quiet --no-deps --only-binary=:all: --dest "$tmp" \
    --python-version 3.11 --implementation cp --abi cp311 \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
    "mujoco==$MUJOCO_VERSION"
  wheel=$(ls "$tmp"/mujoco-*.whl)
  unzip -q -o -j "$wheel" "mujoco/libmujoco.so.$MUJOCO_VERSION" -d "$tmp/lib"
  echo "$MUJOCO_SO_SHA256  $tmp/lib/libmujoco.so.$MUJOCO_VERSION" | sha256sum -c --quiet - \
    || { echo "[setup] checksum mismatch for libmujoco.so.$MUJOCO_VERSION" >&2; exit 1; }
  mkdir -p "$MUJOCO_DIR"
  mv -f "$tmp/lib/libmujoco.so.$MUJOCO_VERSION" "$so"
fi
ln -sf "libmujoco.so.$MUJOCO_VERSION" "$MUJOCO_DIR/libmujoco.so"

if ! command -v cargo >/dev/null; then
  echo "[setup] cargo not found: install Rust (https://rustup.rs) and rerun" >&2; exit 1
fi
log "done"
