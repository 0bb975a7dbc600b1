#!/usr/bin/env bash
# Loads a LeRobot v3 export with the `lerobot` package itself (pytest -m lerobot). lerobot
# 0.6 needs Python >= 3.12 and pulls torch (~5 GB), so it gets a venv of its own
# (~/.cache/replica/lerobot-venv, made once); the tests run in the project's .venv.
#
#   bash scripts/lerobot.sh            # PYTHON312=/path/to/python3.12 to choose the interpreter
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || bash scripts/setup.sh --dev
venv="${REPLICA_LEROBOT_VENV:-$HOME/.cache/replica/lerobot-venv}"
if [ ! -x "$venv/bin/python" ]; then
  py="${PYTHON312:-$(command -v python3.12 || command -v python3.13 || true)}"
  if [ -z "$py" ]; then
    echo "lerobot.sh: lerobot needs Python >= 3.12; set PYTHON312=/path/to/python3.12" >&2
    exit 2
  fi
  "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install -q 'lerobot[dataset]==0.6.1'
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
REPLICA_LEROBOT_PYTHON="$venv/bin/python" exec .venv/bin/python -m pytest -m lerobot tests/recording "$@"
