"""A real episode for the export and replay tests: recorded through REST on the twin while
the primary draws a circle and the follower follows through a fitted map."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import anyio
import pytest

from tests.recording.helpers import R, T, target
from tests.server.conftest import LEFT, RIGHT, api, make_settings, workspace


async def _record(tmp: Path, duration_s: float) -> Path:
    async with api(make_settings(tmp, loop=True)) as c:
        await c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        await c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        map_id = (
            await c.post(
                "/api/v1/maps", json={"primary": "left", "follower": "right", "method": "rdiff"}
            )
        ).json()["id"]
        await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
        await c.put(f"{T}/primary-target", json=target(0.0))
        await c.post(f"{T}/engage")
        await asyncio.sleep(1.2)  # the engage blend, holding the first target
        rec = (await c.post(R, json={"name": "demo", "task": "draw a circle"})).json()
        t0 = time.monotonic()
        n = 0
        while (t := time.monotonic() - t0) < duration_s:
            await c.put(f"{T}/primary-target", json=target(t))
            n += 1
            await asyncio.sleep(max(0.0, n / 50 - (time.monotonic() - t0)))
        await c.post(f"{R}/{rec['id']}/stop")
        return c.app.state.services.recordings.mcap_path(rec["id"])


@pytest.fixture(scope="session")
def episode_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("episode")
    return anyio.run(_record, tmp, 4.0)
