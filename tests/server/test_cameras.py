"""The camera registry: `/api/v1/cameras` CRUD with validation (real SQLite)."""

from __future__ import annotations

import numpy as np
import pytest

from server.app import create_app
from server.settings import load_settings

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
TOKEN = "capture-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
K = [[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]]
T = np.eye(4).tolist()


@pytest.fixture()
def client(tmp_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from starlette.testclient import TestClient

    settings = load_settings(data_dir=tmp_path, api_token=TOKEN, ui=False, loop=False, demo=False)
    with TestClient(create_app(settings)) as c:
        r = c.post("/api/v1/workspaces", json={"name": "left", "robot": "left_arm"}, headers=AUTH)
        assert r.status_code == 201, r.text
        yield c


def _body(**kw):
    body = {
        "workspace": "left",
        "width": 640,
        "height": 480,
        "K": K,
        "dist": [0.0] * 5,
        "T_workspace_camera": T,
    }
    body.update(kw)
    return body


def test_crud_round_trip(client):
    r = client.put("/api/v1/cameras/top", json=_body(), headers=AUTH)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["name"] == "top" and out["K"] == K and out["dist"] == [0.0] * 5
    r = client.put(
        "/api/v1/cameras/top",
        json=_body(width=1280, height=960, K=(np.array(K) * [[2], [2], [1]]).tolist()),
        headers=AUTH,
    )
    assert r.status_code == 200 and r.json()["width"] == 1280
    assert client.get("/api/v1/cameras/top", headers=AUTH).json()["height"] == 960
    r = client.post("/api/v1/cameras", json=_body(name="side"), headers=AUTH)
    assert r.status_code == 201
    names = [c["name"] for c in client.get("/api/v1/cameras", headers=AUTH).json()["cameras"]]
    assert names == ["side", "top"]
    listed = client.get("/api/v1/cameras?workspace=other", headers=AUTH).json()["cameras"]
    assert listed == []
    assert client.post("/api/v1/cameras", json=_body(name="side"), headers=AUTH).status_code == 409
    assert client.delete("/api/v1/cameras/top", headers=AUTH).status_code == 204
    r = client.get("/api/v1/cameras/top", headers=AUTH)
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    assert client.delete("/api/v1/cameras/top", headers=AUTH).status_code == 404


def test_flat_intrinsics_are_accepted(client):
    r = client.put(
        "/api/v1/cameras/flat", json=_body(K=[v for row in K for v in row]), headers=AUTH
    )
    assert r.status_code == 201 and r.json()["K"] == K


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"K": [[800.0, 0.0], [0.0, 800.0]]}, "K", "3x3"),
        ({"K": [1.0, 2.0, 3.0]}, "K", "3x3"),
        ({"K": [[-800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]]}, "K", "focal"),
        ({"K": [[800.0, 0, 900.0], [0, 800.0, 239.5], [0, 0, 1]]}, "K", "principal point"),
        ({"dist": [0.1, 0.2, 0.3]}, "dist", "coefficients"),
        ({"T_workspace_camera": np.eye(3).tolist()}, "T_workspace_camera", "4x4"),
        ({"T_workspace_camera": (2 * np.eye(4)).tolist()}, "T_workspace_camera", "last row"),
        (
            {"T_workspace_camera": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()},
            "T_workspace_camera",
            "det",
        ),
        ({"width": 0}, "width", ""),
        ({"K": "eye"}, "K", ""),
    ],
)
def test_bad_cameras_get_422_naming_the_field(client, change, field, words):
    r = client.put("/api/v1/cameras/bad", json=_body(**change), headers=AUTH)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field and words in err["message"]
    assert client.get("/api/v1/cameras/bad", headers=AUTH).status_code == 404


def test_unknown_workspace_auth_and_name_mismatch(client):
    r = client.put("/api/v1/cameras/x", json=_body(workspace="nowhere"), headers=AUTH)
    assert r.status_code == 404 and r.json()["error"]["field"] == "workspace"
    assert client.put("/api/v1/cameras/x", json=_body()).status_code == 401
    assert client.get("/api/v1/cameras").status_code == 401
    r = client.put("/api/v1/cameras/x", json=_body(name="y"), headers=AUTH)
    assert r.status_code == 422 and r.json()["error"]["field"] == "name"
    r = client.post("/api/v1/cameras", json=_body(), headers=AUTH)
    assert r.status_code == 422 and r.json()["error"]["field"] == "name"
