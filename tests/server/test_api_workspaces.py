import pytest

from tests.server.conftest import LEFT, workspace

pytestmark = pytest.mark.anyio
WS = "/api/v1/workspaces"


async def test_create_get_list_replace_delete(client):
    r = await client.post(WS, json=workspace("left", "left_arm", LEFT))
    assert r.status_code == 201
    body = r.json()
    assert body["name"] == "left" and body["robot"] == "left_arm" and body["frame"] == "workspace"
    assert [k["name"] for k in body["keypoints"]] == list(LEFT)
    red = body["keypoints"][0]
    assert red["position"] == LEFT["red"] and red["wxyz"] is None and red["source"] == "manual"
    assert red["updated_at"] > 0

    r = await client.get(f"{WS}/left")
    assert r.status_code == 200 and r.json() == body
    r = await client.get(WS)
    assert [w["name"] for w in r.json()["workspaces"]] == ["left"]

    new = {
        "robot": "left_arm",
        "frame": "world",
        "keypoints": [{"name": "a", "position": [0, 0, 1]}],
    }
    r = await client.put(f"{WS}/left", json=new)
    assert r.status_code == 200
    assert [k["name"] for k in r.json()["keypoints"]] == ["a"]
    assert r.json()["revision"] == body["revision"] + 1

    assert (await client.delete(f"{WS}/left")).status_code == 204
    assert (await client.get(f"{WS}/left")).status_code == 404
    assert (await client.get(WS)).json() == {"workspaces": []}


async def test_keypoints_upsert_and_remove_one_by_one(client):
    await client.post(WS, json=workspace("w", "arm", {"red": [0.5, 0.2, 1.2]}))
    r = await client.put(
        f"{WS}/w/keypoints/blue", json={"position": [0.7, 0.2, 1.2], "wxyz": [0, 1, 0, 0]}
    )
    assert r.status_code == 201
    rev = r.json()["revision"]
    blue = r.json()["keypoints"][1]
    assert blue["name"] == "blue" and blue["wxyz"] == [0, 1, 0, 0]

    r = await client.put(
        f"{WS}/w/keypoints/red", json={"position": [0.51, 0.2, 1.2], "source": "apriltag"}
    )
    assert r.status_code == 200
    assert r.json()["revision"] == rev + 1
    # An update keeps the keypoint's place in the list.
    assert [k["name"] for k in r.json()["keypoints"]] == ["red", "blue"]
    assert r.json()["keypoints"][0]["source"] == "apriltag"

    assert (await client.delete(f"{WS}/w/keypoints/red")).status_code == 204
    ws = (await client.get(f"{WS}/w")).json()
    assert [k["name"] for k in ws["keypoints"]] == ["blue"]
    assert ws["revision"] == rev + 2
    r = await client.delete(f"{WS}/w/keypoints/red")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


async def test_same_values_do_not_bump_revision(client):
    await client.post(WS, json=workspace("w", "arm", {"red": [0.5, 0.2, 1.2]}))
    r = await client.put(f"{WS}/w/keypoints/red", json={"position": [0.5, 0.2, 1.2]})
    assert r.json()["revision"] == 1


async def test_duplicates_are_409(client):
    assert (await client.post(WS, json=workspace("w", "arm", LEFT))).status_code == 201
    r = await client.post(WS, json=workspace("w", "arm", LEFT))
    assert r.status_code == 409
    assert r.json()["error"] == {
        "code": "duplicate",
        "message": "workspace 'w' already exists",
        "field": "name",
    }
    body = workspace("v", "arm", {})
    body["keypoints"] = [{"name": "a", "position": [0, 0, 1]}, {"name": "a", "position": [1, 0, 1]}]
    r = await client.post(WS, json=body)
    assert r.status_code == 409 and r.json()["error"]["field"] == "keypoints.1.name"


@pytest.mark.parametrize(
    ("keypoint", "field"),
    [
        ({"name": "a", "position": [0, 0]}, "keypoints.0.position"),
        ({"name": "a", "position": [0, 0, 0, 0]}, "keypoints.0.position"),
        ({"name": "a", "position": [0, 0, 1e9]}, "keypoints.0.position.2"),
        ({"name": "a", "position": [0, 0, 1], "wxyz": [1, 0, 0]}, "keypoints.0.wxyz"),
        ({"name": "a", "position": [0, 0, 1], "wxyz": [0.5, 0, 0, 0]}, "keypoints.0.wxyz"),
        ({"name": "a", "position": [0, 0, 1], "source": "laser"}, "keypoints.0.source"),
        ({"name": "bad name!", "position": [0, 0, 1]}, "keypoints.0.name"),
        ({"name": "a", "position": [0, 0, 1], "colour": "red"}, "keypoints.0.colour"),
    ],
)
async def test_bad_keypoints_are_422_naming_the_field(client, keypoint, field):
    body = workspace("w", "arm", {})
    body["keypoints"] = [keypoint]
    r = await client.post(WS, json=body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "validation_error"
    assert err["field"] == field
    assert field in err["message"]


@pytest.mark.parametrize("raw", [b"NaN", b"Infinity", b"-Infinity"])
async def test_non_finite_numbers_are_422(client, raw):
    body = b'{"name":"w","robot":"a","keypoints":[{"name":"k","position":[0,%s,1]}]}' % raw
    r = await client.post(WS, content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.json()["error"]["field"] == "keypoints.0.position.1"
    assert "finite" in r.json()["error"]["message"]
    r = await client.put(
        f"{WS}/w/keypoints/k",
        content=b'{"position":[0,%s,1]}' % raw,
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422


async def test_unknown_workspace_is_404(client):
    for method, url, body in [
        ("GET", f"{WS}/nope", None),
        ("PUT", f"{WS}/nope", {"robot": "a"}),
        ("DELETE", f"{WS}/nope", None),
        ("PUT", f"{WS}/nope/keypoints/k", {"position": [0, 0, 1]}),
        ("DELETE", f"{WS}/nope/keypoints/k", None),
    ]:
        r = await client.request(method, url, json=body)
        assert r.status_code == 404, (method, url, r.text)
        assert r.json()["error"]["code"] == "not_found"
        assert "nope" in r.json()["error"]["message"]


async def test_replace_cannot_rename(client):
    await client.post(WS, json=workspace("w", "arm", {}))
    r = await client.put(f"{WS}/w", json={"name": "other", "robot": "arm"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "name"


async def test_invalid_path_name_is_422(client):
    r = await client.get(f"{WS}/bad%20name")
    assert r.status_code == 422 and r.json()["error"]["field"] == "name"


async def test_keypoints_persist_across_restart(tmp_path):
    from tests.server.conftest import api, make_settings

    settings = make_settings(tmp_path)
    async with api(settings) as c:
        await c.post(WS, json=workspace("w", "arm", LEFT))
        await c.put(f"{WS}/w/keypoints/extra", json={"position": [0.1, 0.2, 0.3]})
    async with api(settings) as c:
        ws = (await c.get(f"{WS}/w")).json()
    assert [k["name"] for k in ws["keypoints"]] == [*LEFT, "extra"]
    assert ws["keypoints"][-1]["position"] == [0.1, 0.2, 0.3]
