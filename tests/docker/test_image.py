"""The image end to end: docker/test-image.sh builds it with buildah on a debootstrapped
Debian base and smoke-tests `replica serve` inside (root only; minutes, so marked slow)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docker" / "test-image.sh"
BOUND_S = 2700  # the script's own bound; a cold run took ~6 min on a loaded 2-core machine


@pytest.mark.slow
@pytest.mark.timeout(BOUND_S + 120)
def test_image_builds_and_serves() -> None:
    if os.geteuid() != 0:
        pytest.skip("buildah --isolation chroot and debootstrap need root")
    if shutil.which("apt-get") is None:
        pytest.skip("the script installs buildah, podman and debootstrap with apt-get")
    done = subprocess.run(
        ["bash", str(SCRIPT), "--timeout", str(BOUND_S)],
        capture_output=True,
        text=True,
        timeout=BOUND_S + 60,
        check=False,
    )
    assert done.returncode == 0, f"{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    assert "PASS:" in done.stdout
