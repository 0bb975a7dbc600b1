#!/usr/bin/env bash
# The interop suite (`pytest -m interop`, tests/interop): replica -> the real
# zenoh-bridge-ros2dds -> DDS -> a ROS 2-shaped DDS driver with the MuJoCo twin behind it, all
# real processes on loopback. On a fresh Debian machine it:
#   1. sets up .venv (scripts/setup.sh --dev) plus the `interop` extra (cyclonedds);
#   2. installs the bridge build's Debian packages (as root: clang, libclang-dev, cmake, g++);
#   3. builds the bridge (interop/bridge: the ros2dds plugin linked into a Zenoh router) into
#      ${REPLICA_INTEROP_CACHE:-~/.cache/replica/interop}, outside the checkout (~1.1 GB). The
#      first build took 56 min on a 2-core machine busy with other work (load 10-25; ~8 min
#      were seen on a quieter one); later runs reuse it (~3 s);
#   4. runs the suite. Extra arguments go to pytest, e.g. `bash scripts/interop.sh -k namespace`.
# Needs a Rust toolchain >= 1.75 (cargo, e.g. from rustup): Debian bookworm's is 1.63.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --dev
.venv/bin/python -m pip install -q -e '.[dev,interop]'

debs=(clang libclang-dev cmake g++ make)
missing=()
for d in "${debs[@]}"; do dpkg -s "$d" >/dev/null 2>&1 || missing+=("$d"); done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "interop.sh: please install these Debian packages: ${missing[*]}" >&2
    exit 2
  fi
fi

if ! command -v cargo >/dev/null 2>&1 && [ -x "$HOME/.cargo/bin/cargo" ]; then
  export PATH="$HOME/.cargo/bin:$PATH"
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "interop.sh: needs a Rust toolchain >= 1.75 (cargo, e.g. from rustup) to build the bridge" >&2
  exit 2
fi

cache="${REPLICA_INTEROP_CACHE:-$HOME/.cache/replica/interop}"
mkdir -p "$cache"
export REPLICA_INTEROP_CACHE="$cache"
log="$cache/build.log"
t0=$(date +%s)
echo "interop.sh: building the bridge in $cache (first time: up to ~1 h on 2 cores; log: $log)"
if ! CARGO_TARGET_DIR="$cache/target" cargo build --release --locked \
    --manifest-path interop/bridge/Cargo.toml >"$log" 2>&1; then
  tail -40 "$log" >&2
  echo "interop.sh: the bridge build failed (full log: $log)" >&2
  exit 1
fi
echo "interop.sh: bridge ready after $(( $(date +%s) - t0 )) s: $cache/target/release/replica-ros2dds-bridge"

export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python -m pytest -m interop tests/interop "$@"
