import json

import numpy as np
import pytest

from tests.server.conftest import LEFT, RIGHT, api, make_settings, workspace

pytestmark = pytest.mark.anyio
T = "/api/v1/teleop"
MAPS = "/api/v1/maps"


async def rdiff_map(client, **over):
    r = await client.post(
        MAPS, json={"primary": "left", "follower": "right", "method": "rdiff", **over}
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


async def test_state_without_loop(cell):
    s = (await cell.get(f"{T}/state")).json()
    assert s["engaged"] is False and s["estop"] is False and s["fault"] is None
    assert s["loop"] is None
    assert s["robots"]["left_arm"]["role"] == "primary"
    right = s["robots"]["right_arm"]
    assert right["role"] == "follower" and right["map_id"] is None and right["target"] is None
    for key in ("actual", "joint_positions", "speed_mps", "limited"):
        assert key in right


async def test_state_machine(cell):
    s = (await cell.post(f"{T}/engage")).json()
    assert s["engaged"] is True
    assert (await cell.post(f"{T}/engage")).status_code == 200  # idempotent
    s = (await cell.post(f"{T}/disengage")).json()
    assert s["engaged"] is False
    await cell.post(f"{T}/engage")
    s = (await cell.post(f"{T}/estop")).json()
    assert s["estop"] is True and s["engaged"] is False
    r = await cell.post(f"{T}/engage")
    assert r.status_code == 409 and r.json()["error"]["code"] == "estop_active"
    r = await cell.put(f"{T}/primary-target", json={"position": [0.6, 0.3, 1.1]})
    assert r.status_code == 409 and r.json()["error"]["code"] == "estop_active"
    s = (await cell.post(f"{T}/reset")).json()
    assert s["estop"] is False and s["engaged"] is False and s["fault"] is None
    assert (await cell.post(f"{T}/engage")).json()["engaged"] is True


async def test_primary_target_and_follower_target_through_the_map(cell):
    map_id = await rdiff_map(cell)
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
    assert r.status_code == 200
    assert r.json()["robots"]["right_arm"]["map_id"] == map_id
    r = await cell.put(f"{T}/primary-target", json={"position": LEFT["blue"], "wxyz": [1, 0, 0, 0]})
    assert r.status_code == 200
    s = r.json()
    assert s["robots"]["left_arm"]["target"]["position"] == LEFT["blue"]
    follower = s["robots"]["right_arm"]["target"]["position"]
    assert np.linalg.norm(np.subtract(follower, RIGHT["blue"])) < 0.02
    mapped = (await cell.post(f"{MAPS}/{map_id}/evaluate", json={"position": LEFT["blue"]})).json()
    assert np.allclose(follower, mapped["position"], atol=1e-12)


@pytest.mark.parametrize(
    ("body", "field", "code"),
    [
        ({"position": [5.0, 0.3, 1.1]}, "position", "outside_workspace"),
        ({"position": [0.6, 0.3]}, "position", "validation_error"),
        ({"position": [0.6, 0.3, 1.1], "wxyz": [0, 0, 0, 0]}, "wxyz", "validation_error"),
    ],
)
async def test_bad_primary_target_is_422(cell, body, field, code):
    r = await cell.put(f"{T}/primary-target", json=body)
    assert r.status_code == 422
    assert r.json()["error"]["field"] == field and r.json()["error"]["code"] == code


async def test_primary_target_nan_is_422(cell):
    r = await cell.put(
        f"{T}/primary-target",
        content=b'{"position": [0.6, NaN, 1.1]}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422


async def test_map_assignment_rules(cell):
    map_id = await rdiff_map(cell)
    r = await cell.put(f"{T}/followers/left_arm/map", json={"map_id": map_id})
    assert r.status_code == 422 and r.json()["error"]["field"] == "robot"
    r = await cell.put(f"{T}/followers/ghost/map", json={"map_id": map_id})
    assert r.status_code == 404
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": 999})
    assert r.status_code == 404
    # A map into another robot's workspace cannot drive right_arm.
    await cell.post("/api/v1/workspaces", json=workspace("third", "third_arm", RIGHT))
    other = await rdiff_map(cell, follower="third")
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": other})
    assert r.status_code == 422 and r.json()["error"]["field"] == "map_id"
    # Stale maps are refused until refitted.
    await cell.put("/api/v1/workspaces/right/keypoints/red", json={"position": [0.51, 0.2, 1.2]})
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
    assert r.status_code == 409 and r.json()["error"]["code"] == "map_stale"
    await cell.post(f"{MAPS}/{map_id}/refit")
    assert (
        await cell.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
    ).status_code == 200
    s = (await cell.put(f"{T}/followers/right_arm/map", json={"map_id": None})).json()
    assert s["robots"]["right_arm"]["map_id"] is None


async def test_admission_refuses_steep_maps_unless_forced(tmp_path):
    settings = make_settings(tmp_path, control={"max_gradient": 1.5})
    async with api(settings) as c:
        await c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        await c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        map_id = await rdiff_map(c)
        r = await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
        assert r.status_code == 409
        assert r.json()["error"]["code"] == "map_not_admissible"
        assert "max gradient" in r.json()["error"]["message"]
        r = await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id, "force": True})
        assert r.status_code == 200


async def test_folding_maps_are_never_admitted(cell):
    map_id = await rdiff_map(cell)
    store = cell.app.state.services.store
    with store.transaction() as conn:
        q = json.loads(conn.execute("SELECT quality FROM maps WHERE id=?", (map_id,)).fetchone()[0])
        q.update(folds=True, min_det=-0.2)
        conn.execute("UPDATE maps SET quality=? WHERE id=?", (json.dumps(q), map_id))
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": map_id, "force": True})
    assert r.status_code == 409 and "folds" in r.json()["error"]["message"]


async def test_assignment_persists_across_restart(tmp_path):
    settings = make_settings(tmp_path)
    async with api(settings) as c:
        await c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        await c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        map_id = await rdiff_map(c)
        await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
    async with api(settings) as c:
        s = (await c.get(f"{T}/state")).json()
    assert s["robots"]["right_arm"]["map_id"] == map_id


async def test_demo_on_first_start_only(tmp_path):
    settings = make_settings(tmp_path, demo=True)
    async with api(settings) as c:
        names = [w["name"] for w in (await c.get("/api/v1/workspaces")).json()["workspaces"]]
        assert names == ["left", "right"]
        left = (await c.get("/api/v1/workspaces/left")).json()
        assert left["robot"] == "left_arm"
        assert {k["name"]: k["position"] for k in left["keypoints"]} == LEFT
        maps = (await c.get(MAPS)).json()["maps"]
        assert len(maps) == 1 and maps[0]["method"] == "tadiff"
        assert (maps[0]["primary"], maps[0]["follower"]) == ("left", "right")
        s = (await c.get(f"{T}/state")).json()
        assert s["robots"]["right_arm"]["map_id"] == maps[0]["id"]
        assert s["robots"]["left_arm"]["role"] == "primary"
        await c.put(f"{T}/followers/right_arm/map", json={"map_id": None})
        await c.delete("/api/v1/workspaces/right", params={"cascade": "true"})
    async with api(settings) as c:
        names = [w["name"] for w in (await c.get("/api/v1/workspaces")).json()["workspaces"]]
        assert names == ["left"]
