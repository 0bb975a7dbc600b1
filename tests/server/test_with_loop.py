"""The app with the real control loop and MuJoCo twin: the teleop surface drives the loop."""

import asyncio
import time

import numpy as np
import pytest

from tests.server.conftest import LEFT, RIGHT, api, make_settings, workspace

pytestmark = pytest.mark.anyio
T = "/api/v1/teleop"


async def _until(c, pred, timeout_s: float = 30.0) -> dict:
    """The first teleop state that satisfies `pred` (the loop applies commands on its next
    tick, which a loaded machine may delay past the service's short settle wait)."""
    deadline = time.monotonic() + timeout_s
    while True:
        s = (await c.get(f"{T}/state")).json()
        if pred(s) or time.monotonic() > deadline:
            return s
        await asyncio.sleep(0.01)


async def test_teleop_commands_reach_the_control_loop(tmp_path):
    # A watchdog longer than any stall of this test: engaging has exactly one outcome.
    settings = make_settings(tmp_path, loop=True, control={"watchdog_timeout_s": 60.0})
    async with api(settings) as c:
        ready = (await c.get("/readyz")).json()
        assert ready["loop"] is True, c.app.state.services.runtime.problems
        s = (await c.get(f"{T}/state")).json()
        assert s["loop"] is not None and s["loop"]["rate_hz"] > 0
        assert s["robots"]["left_arm"]["role"] == "primary"
        assert len(s["robots"]["right_arm"]["joint_positions"]) == 6
        assert s["robots"]["right_arm"]["actual"] is not None

        await c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        await c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        r = await c.post(
            "/api/v1/maps", json={"primary": "left", "follower": "right", "method": "rdiff"}
        )
        map_id = r.json()["id"]
        s = (await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})).json()
        assert s["robots"]["right_arm"]["map_id"] == map_id

        target = {"position": [0.6, 0.3, 1.1], "wxyz": [0.0, 1.0, 0.0, 0.0]}
        assert (await c.put(f"{T}/primary-target", json=target)).status_code == 200
        r = await c.post(f"{T}/engage")
        assert r.status_code == 200, r.text
        assert r.json()["fault"] is None
        s = await _until(c, lambda s: s["engaged"])
        assert s["engaged"] is True and s["fault"] is None and s["estop"] is False
        # The loop maps the primary target through the assigned map.
        for _ in range(20):
            await c.put(f"{T}/primary-target", json=target)
            await asyncio.sleep(0.05)
        s = await _until(c, lambda s: s["robots"]["right_arm"]["target"] is not None)
        assert s["engaged"] is True and s["fault"] is None
        mapped = (
            await c.post(f"/api/v1/maps/{map_id}/evaluate", json={"position": target["position"]})
        ).json()
        follower = s["robots"]["right_arm"]["target"]["position"]
        assert np.allclose(follower, mapped["position"], atol=1e-6)

        s = (await c.post(f"{T}/estop")).json()
        assert s["estop"] is True and s["engaged"] is False
        r = await c.post(f"{T}/engage")
        assert r.status_code == 409
        s = (await c.post(f"{T}/reset")).json()
        assert s["estop"] is False
        r = await c.put(f"{T}/primary-target", json={"position": [3.0, 0.3, 1.1]})
        assert r.status_code == 422
