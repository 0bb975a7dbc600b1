#!/usr/bin/env bash
# Sets up (system packages, .venv with dev extras) and runs lint, the default test suite and,
# as root, the container image smoke test (docker/test-image.sh).
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --dev
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest "$@"
# The production image, built with buildah and smoke-tested (root only; ~3 min warm, ~12 cold).
# Set REPLICA_TEST_IMAGE=0 to leave it out.
if [ "$#" -eq 0 ] && [ "$(id -u)" = 0 ] && [ "${REPLICA_TEST_IMAGE:-1}" = 1 ]; then
  .venv/bin/python -m pytest -m slow tests/docker/test_image.py
fi
