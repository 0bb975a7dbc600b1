#!/usr/bin/env bash
# Sets up everything replica needs on a fresh Debian machine: system packages (when root),
# a virtualenv in .venv with replica installed editable. Idempotent; safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

want_dev=0
for arg in "$@"; do
  case "$arg" in
    --dev) want_dev=1 ;;
    *) echo "setup.sh: unknown argument '$arg' (known: --dev)" >&2; exit 2 ;;
  esac
done

# Offscreen MuJoCo rendering (EGL/OSMesa); chromium for the browser tests.
debs=(libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglx-mesa0)
[ "$want_dev" = 1 ] && debs+=(chromium strace)  # strace: the store's fsync test
missing=()
for d in "${debs[@]}"; do dpkg -s "$d" >/dev/null 2>&1 || missing+=("$d"); done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup.sh: please install these Debian packages: ${missing[*]}" >&2
  fi
fi

python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [ "$want_dev" = 1 ]; then
  .venv/bin/python -m pip install -q -e '.[dev]'
else
  .venv/bin/python -m pip install -q -e .
fi
