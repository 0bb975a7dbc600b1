"""Shared by the recording tests: drive the twin through REST while an episode records."""

from __future__ import annotations

import math
import time
from typing import Any

T = "/api/v1/teleop"
R = "/api/v1/recordings"
DOWN = [0.0, 1.0, 0.0, 0.0]


def target(t_s: float) -> dict[str, Any]:
    """A slow circle in the primary's box (a demonstration)."""
    return {
        "position": [
            0.6 + 0.08 * math.cos(0.8 * t_s),
            0.3 + 0.08 * math.sin(0.8 * t_s),
            1.1 + 0.03 * math.sin(1.6 * t_s),
        ],
        "wxyz": DOWN,
    }


def stream_sync(client: Any, base: str, duration_s: float, rate_hz: float = 50.0) -> int:
    """PUT primary targets at rate_hz for duration_s (httpx.Client); returns how many."""
    t0 = time.monotonic()
    n = 0
    while (t := time.monotonic() - t0) < duration_s:
        r = client.put(f"{base}{T}/primary-target", json=target(t))
        assert r.status_code == 200, r.text
        n += 1
        time.sleep(max(0.0, (n / rate_hz) - (time.monotonic() - t0)))
    return n
