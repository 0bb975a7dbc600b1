import numpy as np
import pytest

from tests.server.conftest import LEFT, RIGHT, api, make_settings, workspace

pytestmark = pytest.mark.anyio
MAPS = "/api/v1/maps"
WS = "/api/v1/workspaces"
FIT = {"primary": "left", "follower": "right", "method": "rdiff"}


async def fit(client, **over):
    r = await client.post(MAPS, json={**FIT, **over})
    assert r.status_code == 201, r.text
    return r.json()


async def test_fit_returns_the_contract_fields(cell):
    m = await fit(cell)
    for key in ("id", "primary", "follower", "method", "report", "quality", "stale"):
        assert key in m
    assert (m["primary"], m["follower"], m["method"], m["stale"]) == (
        "left",
        "right",
        "rdiff",
        False,
    )
    assert m["keypoints"] == sorted(LEFT)
    assert m["report"]["error_max_m"] < 0.05 and m["report"]["iterations"] >= 1
    assert m["quality"]["max_gradient"] > 0 and m["quality"]["folds"] is False
    assert m["orientation"] is False
    assert (await cell.get(f"{MAPS}/{m['id']}")).json() == m
    assert [x["id"] for x in (await cell.get(MAPS)).json()["maps"]] == [m["id"]]
    assert (await cell.get(MAPS, params={"primary": "right"})).json() == {"maps": []}


async def test_keypoints_correspond_by_name_not_order(cell):
    m1 = await fit(cell)
    shuffled = workspace("right2", "right_arm", dict(reversed(list(RIGHT.items()))))
    await cell.post(WS, json=shuffled)
    m2 = await fit(cell, follower="right2")
    p = {"position": LEFT["green"]}
    a = (await cell.post(f"{MAPS}/{m1['id']}/evaluate", json=p)).json()
    b = (await cell.post(f"{MAPS}/{m2['id']}/evaluate", json=p)).json()
    assert np.allclose(a["position"], b["position"], atol=1e-12)
    assert np.linalg.norm(np.subtract(a["position"], RIGHT["green"])) < 0.02


async def test_default_method_comes_from_settings(tmp_path):
    async with api(make_settings(tmp_path, default_method="diff")) as c:
        await c.post(WS, json=workspace("left", "left_arm", LEFT))
        await c.post(WS, json=workspace("right", "right_arm", RIGHT))
        r = await c.post(MAPS, json={"primary": "left", "follower": "right"})
        assert r.status_code == 201 and r.json()["method"] == "diff"


async def test_unknown_method_is_422(cell):
    r = await cell.post(MAPS, json={**FIT, "method": "magic"})
    assert r.status_code == 422
    assert r.json()["error"]["field"] == "method" and "magic" in r.json()["error"]["message"]


async def test_unknown_option_fails_the_fit_with_a_reason(cell):
    r = await cell.post(MAPS, json={**FIT, "options": {"frobnicate": 3}})
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "fit_failed" and "frobnicate" in err["message"]
    assert err["field"] == "options.frobnicate"


async def test_too_few_shared_keypoint_names_is_409(cell):
    others = {"a": [0.5, 0.2, 1.2], "b": [0.7, 0.2, 1.2], "c": [0.7, 0.4, 1.2]}
    await cell.post(WS, json=workspace("other", "right_arm", others))
    r = await cell.post(MAPS, json={**FIT, "follower": "other"})
    assert r.status_code == 409
    assert r.json()["error"]["code"] == "too_few_shared_keypoints"
    assert "share 0" in r.json()["error"]["message"]


async def test_workspace_with_too_few_keypoints_is_409(cell):
    # The stored workspace's state, not the request's shape: 409, as too few shared names.
    await cell.post(WS, json=workspace("empty", "right_arm", {}))
    r = await cell.post(MAPS, json={**FIT, "follower": "empty"})
    assert r.status_code == 409
    assert r.json()["error"]["code"] == "too_few_keypoints"
    assert r.json()["error"]["field"] == "follower"


async def test_fit_errors_404_and_422(cell):
    r = await cell.post(MAPS, json={**FIT, "follower": "nope"})
    assert r.status_code == 404 and "nope" in r.json()["error"]["message"]
    r = await cell.post(MAPS, json={**FIT, "follower": "left"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "follower"
    r = await cell.post(MAPS, json={"primary": "left"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "follower"


async def test_keypoint_change_makes_map_stale_until_refit(cell):
    m = await fit(cell)
    r = await cell.put(f"{WS}/right/keypoints/red", json={"position": [0.52, 0.2, 1.2]})
    assert r.status_code == 200
    stale = (await cell.get(f"{MAPS}/{m['id']}")).json()
    assert stale["stale"] is True
    r = await cell.post(f"{MAPS}/{m['id']}/refit")
    assert r.status_code == 200
    fresh = r.json()
    assert fresh["id"] == m["id"] and fresh["stale"] is False
    assert fresh["updated_at"] >= m["updated_at"]
    red = (await cell.post(f"{MAPS}/{m['id']}/evaluate", json={"position": LEFT["red"]})).json()
    assert np.linalg.norm(np.subtract(red["position"], [0.52, 0.2, 1.2])) < 0.02
    # Removing a keypoint makes it stale too.
    await cell.delete(f"{WS}/left/keypoints/yellow")
    again = (await cell.get(f"{MAPS}/{m['id']}")).json()
    assert again["stale"] is True
    assert (await cell.post(f"{MAPS}/{m['id']}/refit")).json()["keypoints"] == [
        "blue",
        "green",
        "red",
    ]


async def test_evaluate_single_batch_jacobian_velocity(cell):
    m = await fit(cell)
    url = f"{MAPS}/{m['id']}/evaluate"
    rng = np.random.default_rng(3)
    pts = rng.uniform([0.4, 0.1, 1.0], [0.8, 0.5, 1.3], size=(5, 3))
    v = [0.1, -0.05, 0.02]
    one = (
        await cell.post(
            url,
            json={
                "position": pts[0].tolist(),
                "wxyz": [1, 0, 0, 0],
                "velocity": v,
                "jacobian": True,
            },
        )
    ).json()
    J = np.array(one["jacobian"])
    assert J.shape == (3, 3)
    assert np.allclose(one["velocity"], J @ v, atol=1e-9)
    assert len(one["wxyz"]) == 4 and abs(np.linalg.norm(one["wxyz"]) - 1) < 1e-9
    batch = (await cell.post(url, json={"poses": [{"position": p.tolist()} for p in pts]})).json()[
        "poses"
    ]
    assert len(batch) == 5
    assert np.allclose(batch[0]["position"], one["position"], atol=1e-12)
    for p, out in zip(pts, batch, strict=True):
        single = (await cell.post(url, json={"position": p.tolist()})).json()
        assert np.allclose(single["position"], out["position"], atol=1e-12)
        assert out["wxyz"] is None


async def test_evaluate_is_the_stored_map_after_restart(tmp_path):
    settings = make_settings(tmp_path)
    p = {"position": [0.6, 0.3, 1.1], "wxyz": [1, 0, 0, 0]}
    async with api(settings) as c:
        await c.post(WS, json=workspace("left", "left_arm", LEFT))
        await c.post(WS, json=workspace("right", "right_arm", RIGHT))
        m = await fit(c)
        before = (await c.post(f"{MAPS}/{m['id']}/evaluate", json=p)).json()
    async with api(settings) as c:
        after = (await c.post(f"{MAPS}/{m['id']}/evaluate", json=p)).json()
        assert (await c.get(f"{MAPS}/{m['id']}")).json() == m
    assert np.allclose(before["position"], after["position"], atol=1e-12)
    assert np.allclose(before["wxyz"], after["wxyz"], atol=1e-12)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"position": [0.6, 0.3]}, "position"),
        ({"position": [0.6, 0.3, 1.1], "wxyz": [2, 0, 0, 0]}, "wxyz"),
        ({"position": [0.6, 0.3, 1.1], "wxyz": [0.9, 0, 0, 0]}, "wxyz"),
        ({"position": [0.6, 0.3, 1.1], "velocity": [1, 2]}, "velocity"),
        ({"poses": []}, "poses"),
        (
            {"poses": [{"position": [0, 0, 1], "wxyz": [1, 0, 0, 0]}, {"position": [0, 0, 1]}]},
            "poses",
        ),
        ({"poses": [{"position": [0, 0, 1]}] * 10_001}, "poses"),
    ],
)
async def test_bad_evaluate_input_is_422(cell, body, field):
    m = await fit(cell)
    r = await cell.post(f"{MAPS}/{m['id']}/evaluate", json=body)
    assert r.status_code == 422, r.text[:300]
    assert r.json()["error"]["field"].startswith(field), r.json()


async def test_evaluate_nan_is_422(cell):
    m = await fit(cell)
    r = await cell.post(
        f"{MAPS}/{m['id']}/evaluate",
        content=b'{"position": [0.5, NaN, 1.0]}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and "finite" in r.json()["error"]["message"]


async def test_batch_of_10000_poses(cell):
    m = await fit(cell)
    pts = np.random.default_rng(0).uniform([0.3, 0.0, 0.9], [0.9, 0.6, 1.4], size=(10_000, 3))
    body = {"poses": [{"position": [round(v, 5) for v in p]} for p in pts.tolist()]}
    r = await cell.post(f"{MAPS}/{m['id']}/evaluate", json=body)
    assert r.status_code == 200
    assert len(r.json()["poses"]) == 10_000


async def test_unknown_map_is_404(cell):
    for method, url in [
        ("GET", f"{MAPS}/999"),
        ("DELETE", f"{MAPS}/999"),
        ("POST", f"{MAPS}/999/refit"),
    ]:
        r = await cell.request(method, url)
        assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = await cell.post(f"{MAPS}/999/evaluate", json={"position": [0.5, 0.2, 1.2]})
    assert r.status_code == 404
    r = await cell.get(f"{MAPS}/abc")
    assert r.status_code == 422 and r.json()["error"]["field"] == "id"


async def test_delete_map_and_workspace_in_use(cell):
    m = await fit(cell)
    r = await cell.delete(f"{WS}/left")
    assert r.status_code == 409 and r.json()["error"]["code"] == "in_use"
    r = await cell.put("/api/v1/teleop/followers/right_arm/map", json={"map_id": m["id"]})
    assert r.status_code == 200, r.text
    r = await cell.delete(f"{MAPS}/{m['id']}")
    assert r.status_code == 409 and "right_arm" in r.json()["error"]["message"]
    r = await cell.delete(f"{WS}/left", params={"cascade": "true"})
    assert r.status_code == 409
    await cell.put("/api/v1/teleop/followers/right_arm/map", json={"map_id": None})
    assert (await cell.delete(f"{WS}/left", params={"cascade": "true"})).status_code == 204
    assert (await cell.get(f"{MAPS}/{m['id']}")).status_code == 404


async def test_orientations_are_fitted_when_every_shared_keypoint_has_one(client):
    q = [0.9238795, 0.0, 0.0, 0.3826834]
    for name, robot, kps, wxyz in (
        ("left", "left_arm", LEFT, [1, 0, 0, 0]),
        ("right", "right_arm", RIGHT, q),
    ):
        body = workspace(name, robot, kps)
        for k in body["keypoints"]:
            k["wxyz"] = wxyz
        await client.post(WS, json=body)
    m = await fit(client)
    assert m["orientation"] is True
    out = (
        await client.post(
            f"{MAPS}/{m['id']}/evaluate", json={"position": LEFT["red"], "wxyz": [1, 0, 0, 0]}
        )
    ).json()
    assert abs(abs(np.dot(out["wxyz"], q)) - 1) < 0.05


async def test_sharing_fewer_names_than_the_method_needs_is_409(client):
    a = {"red": [0.5, 0.2, 1.2], "blue": [0.7, 0.2, 1.2], "x": [0.7, 0.4, 1.2]}
    b = {"red": [0.5, 0.2, 1.1], "blue": [0.7, 0.2, 1.1], "y": [0.7, 0.4, 1.1]}
    await client.post(WS, json=workspace("a", "left_arm", a))
    await client.post(WS, json=workspace("b", "right_arm", b))
    r = await client.post(MAPS, json={"primary": "a", "follower": "b", "method": "tadiff"})
    assert r.status_code == 409
    err = r.json()["error"]
    assert err["code"] == "too_few_shared_keypoints" and "share 2" in err["message"]
    # The same two shared names are enough for a method that needs fewer.
    r = await client.post(MAPS, json={"primary": "a", "follower": "b", "method": "rdiff"})
    assert r.status_code == 201 and r.json()["keypoints"] == ["blue", "red"]
    # A workspace with fewer keypoints than the method needs at all: 409.
    await client.post(WS, json=workspace("c", "right_arm", {"red": [0.5, 0.2, 1.0]}))
    r = await client.post(MAPS, json={"primary": "a", "follower": "c", "method": "tadiff"})
    assert r.status_code == 409 and r.json()["error"]["code"] == "too_few_keypoints"
