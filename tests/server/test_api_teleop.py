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
    err = r.json()["error"]
    assert r.status_code == 409 and err["field"] == "robot" and err["code"] == "not_a_follower"
    assert "'left_arm' is the primary" in err["message"]
    r = await cell.put(f"{T}/followers/ghost/map", json={"map_id": map_id})
    assert r.status_code == 404
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": 999})
    assert r.status_code == 404
    # A map into another robot's workspace cannot drive right_arm.
    await cell.post("/api/v1/workspaces", json=workspace("third", "third_arm", RIGHT))
    other = await rdiff_map(cell, follower="third")
    r = await cell.put(f"{T}/followers/right_arm/map", json={"map_id": other})
    err = r.json()["error"]
    assert r.status_code == 409 and err["field"] == "map_id" and err["code"] == "map_wrong_robot"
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


def _stored_quality(client, map_id: int, **changes) -> dict:
    """Replace fields of map `map_id`'s stored quality; returns the new quality."""
    store = client.app.state.services.store
    with store.transaction() as conn:
        row = conn.execute("SELECT quality FROM maps WHERE id=?", (map_id,)).fetchone()
        q = {**json.loads(row[0]), **changes}
        conn.execute("UPDATE maps SET quality=? WHERE id=?", (json.dumps(q), map_id))
    return q


async def _refused_as_folding(client, map_id: int) -> None:
    for force in (False, True):  # force lifts the gradient limit, never the fold rule
        body = {"map_id": map_id, "force": force}
        r = await client.put(f"{T}/followers/right_arm/map", json=body)
        assert r.status_code == 409, r.text
        assert r.json()["error"]["code"] == "map_not_admissible"
        assert "folds" in r.json()["error"]["message"]
    s = (await client.get(f"{T}/state")).json()
    assert s["robots"]["right_arm"]["map_id"] is None


async def test_a_fitted_mirror_map_is_refused_by_its_negative_determinant(client):
    """A mirror-image layout: the affine fit is exact, with det J = -1 everywhere. That is no
    fold in `quality` (one strict sign), but it reverses handedness: the REST rule's
    `min_det <= 0` clause alone refuses it."""
    mirrored = {k: [x, 0.64 - y, z] for k, (x, y, z) in LEFT.items()}
    await client.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
    await client.post("/api/v1/workspaces", json=workspace("right", "right_arm", mirrored))
    r = await client.post(MAPS, json={"primary": "left", "follower": "right", "method": "affine"})
    assert r.status_code == 201, r.text
    q = r.json()["quality"]
    assert q["folds"] is False and q["orientation_reversing"] is True
    assert q["min_det"] == pytest.approx(-1.0) and q["max_gradient"] == pytest.approx(1.0)
    await _refused_as_folding(client, r.json()["id"])


async def test_a_map_with_non_finite_values_is_refused(cell):
    """A stored map whose parameters went non-finite, with the quality `mapping.quality`
    gives it (every Jacobian NaN: folds, and no max gradient); then each of those two
    clauses on its own."""
    import math

    import mapping

    r = await cell.post(MAPS, json={"primary": "left", "follower": "right", "method": "affine"})
    map_id = r.json()["id"]
    store = cell.app.state.services.store
    with store.transaction() as conn:
        row = conn.execute("SELECT params FROM maps WHERE id=?", (map_id,)).fetchone()
        params = json.loads(row[0])
        params["params"]["A"][0][0] = math.nan
        conn.execute("UPDATE maps SET params=? WHERE id=?", (json.dumps(params), map_id))
    box = cell.app.state.services.maps.config
    quality = mapping.quality(
        mapping.from_dict(params), box.box_lo_m, box.box_hi_m, spacing=box.quality_spacing_m
    ).to_dict()
    assert quality["non_finite"] == quality["n_points"] > 0 and quality["folds"]
    finite = {
        k: (v if not isinstance(v, float) or math.isfinite(v) else None)
        for k, v in quality.items()
        if not isinstance(v, (list, tuple))
    }
    _stored_quality(cell, map_id, **finite)
    await _refused_as_folding(cell, map_id)
    # Each clause alone: no max gradient (a map that could not be measured) ...
    q = _stored_quality(cell, map_id, folds=False)
    assert q["max_gradient"] is None and q["min_det"] is None
    await _refused_as_folding(cell, map_id)


async def test_the_folds_flag_alone_refuses_a_map(cell):
    """... and the `folds` flag with an otherwise healthy quality (positive determinants, a
    small gradient): e.g. a map that is non-finite at some grid points only."""
    map_id = await rdiff_map(cell)
    q = _stored_quality(cell, map_id, folds=True, non_finite=1)
    assert q["min_det"] > 0 and q["max_gradient"] < 50
    await _refused_as_folding(cell, map_id)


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


async def test_the_admission_boundaries(tmp_path):
    """det J = 0 is a fold (the map collapses a direction); a max gradient equal to the limit
    is within it."""
    async with api(make_settings(tmp_path, control={"max_gradient": 5.0})) as c:
        await c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        await c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        map_id = await rdiff_map(c)
        _stored_quality(c, map_id, folds=False, min_det=0.0)
        await _refused_as_folding(c, map_id)
        _stored_quality(c, map_id, min_det=0.5, max_gradient=5.0)
        r = await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
        assert r.status_code == 200, r.text
        _stored_quality(c, map_id, max_gradient=5.0 + 1e-9)
        r = await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})
        assert r.status_code == 409 and "max gradient" in r.json()["error"]["message"]


async def _refusal(client, map_id: int, **body) -> tuple[str, str, str]:
    r = await client.put(f"{T}/followers/right_arm/map", json={"map_id": map_id, **body})
    assert r.status_code == 409, r.text
    err = r.json()["error"]
    return err["message"], err["field"], err["code"]


async def test_every_map_refusal_names_the_map_the_field_and_the_rule(cell):
    """Each of admission's refusals: the message says what is wrong with which map, `field`
    is map_id, `code` the rule."""
    await cell.post("/api/v1/workspaces", json=workspace("third", "third_arm", RIGHT))
    into_third = await rdiff_map(cell, follower="third")
    assert await _refusal(cell, into_third) == (
        f"map_id: map {into_third} maps into workspace 'third' of robot 'third_arm', "
        "not of 'right_arm'",
        "map_id",
        "map_wrong_robot",
    )
    from_third = await rdiff_map(cell, primary="third")
    assert await _refusal(cell, from_third) == (
        f"map_id: map {from_third} starts from workspace 'third' of robot 'third_arm', "
        "not of the primary 'left_arm'",
        "map_id",
        "map_wrong_robot",
    )
    map_id = await rdiff_map(cell)
    _stored_quality(cell, map_id, folds=True)
    message, field, code = await _refusal(cell, map_id)
    assert message.startswith(f"map {map_id} folds (min det J = ")
    assert message.endswith(") and is no diffeomorphism: it can never drive a follower")
    assert (field, code) == ("map_id", "map_not_admissible")
    _stored_quality(cell, map_id, folds=False, max_gradient=1e3)
    message, field, code = await _refusal(cell, map_id)
    assert message == (
        f"map {map_id} has max gradient 1e+03 > the limit 50 (control.max_gradient): the "
        "follower would move too fast; pass force=true to accept it anyway"
    )
    assert (field, code) == ("map_id", "map_not_admissible")
    await cell.put("/api/v1/workspaces/right/keypoints/red", json={"position": [0.51, 0.2, 1.2]})
    assert await _refusal(cell, map_id) == (
        f"map {map_id} is stale (keypoints changed since the fit): refit it first",
        "map_id",
        "map_stale",
    )
    # Its follower workspace deleted under it (a delete racing the assignment: the API's own
    # delete refuses while maps use a workspace, so the row goes directly).
    await cell.post("/api/v1/workspaces", json=workspace("right2", "right_arm", RIGHT))
    gone = await rdiff_map(cell, follower="right2")
    with cell.app.state.services.store.transaction() as conn:
        conn.execute("DELETE FROM workspaces WHERE name = 'right2'")
    assert await _refusal(cell, gone) == (
        f"map {gone}: its workspaces no longer exist",
        "map_id",
        "map_stale",
    )
