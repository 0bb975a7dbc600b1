"""The schema's `x-replica-*` rules: each is documented, honoured by the fuzz harness, and
means what the server does (a body breaking it is refused; the harness's projection of it is
accepted)."""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Iterator
from typing import Any

import jsonschema_rs
import pytest
import requests
from schemathesis.transport.serialization import Binary

from server import schemas
from tests.server import schema_rules
from tests.server.conftest import AUTH, REPO, LiveServer

pytestmark = pytest.mark.anyio

HANDLED = {
    schemas.UNIT_NORM,
    schemas.RIGID,
    schemas.PRINCIPAL_POINT,
    schemas.DISTINCT,
    schemas.OPTIONS_OF,
    schemas.EQUALS_PATH,
    schemas.SAME_PRESENCE,
    schemas.IN_BOX,
    schemas.SHOWS_TAGS,
}


def _keys(node: Any) -> set[str]:
    if isinstance(node, dict):
        own = {k for k in node if k.startswith("x-replica-")}
        return own.union(*(_keys(v) for v in node.values()))
    if isinstance(node, list):
        return set().union(*(_keys(v) for v in node))
    return set()


async def test_every_declared_rule_is_documented_and_honoured(client):
    doc = (await client.get("/openapi.json")).json()
    declared = _keys(doc)
    assert declared == HANDLED, declared ^ HANDLED
    api_md = (REPO / "docs" / "api.md").read_text()
    for key in declared:
        assert re.search(rf"`{re.escape(key)}`", api_md), f"{key} is not in docs/api.md"


def _body_schema(doc: dict[str, Any], path: str, method: str) -> Any:
    return doc["paths"][path][method]["requestBody"]["content"]["application/json"]["schema"]


CAMERA = {
    "name": "cam",
    "workspace": "left",
    "width": 640,
    "height": 480,
    "K": [[500.0, 0, 700.0], [0, 500.0, 240.0], [0, 0, 1]],  # cx outside the image
    "dist": [],
    # A rotation that is not orthonormal.
    "T_workspace_camera": [[1, 0.5, 0, 0.1], [0, 1, 0, 0.2], [0, 0, 1, 2.0], [0, 0, 0, 1]],
}
KEYPOINT_WS = {
    "name": "q",
    "robot": "left_arm",
    "keypoints": [{"name": "a", "position": [0.1, 0.2, 0.3], "wxyz": [0, 0, 0, 0]}],
}


@pytest.mark.parametrize(
    ("path", "method", "body", "field"),
    [
        ("/api/v1/cameras", "post", CAMERA, "K"),
        ("/api/v1/workspaces", "post", KEYPOINT_WS, "keypoints.0.wxyz"),
    ],
)
async def test_a_body_breaking_a_rule_is_refused_and_its_projection_accepted(
    cell, path, method, body, field
):
    doc = (await cell.get("/openapi.json")).json()
    r = await cell.request(method.upper(), path, json=body)
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text
    schema = _body_schema(doc, path, method)
    projected = schema_rules.project(schema, copy.deepcopy(body), doc, {})
    r = await cell.request(method.upper(), path, json=projected)
    assert r.status_code == 201, r.text


# x-replica-shows-tags: a capture form's frames, rendered by the harness -----------------------
CAPTURE = "/api/v1/workspaces/{name}/capture"
TAG_MAP = {"tags": {"7": "seven"}, "tag_size_m": 0.05, "offset_m": [0.0, 0.0, -0.02]}
# camera_params as a generator draws them: schema-valid, but no tag fits in such an image.
WILD_PARAMS = {
    "K": [[900000.0, 5000.0, 19000.0], [0, 3.0, 1.5], [0, 0, 1]],
    "dist": [0.5, -3.0, 0.01, 0.0, 40.0],
    "width": 20000,
    "height": 2,
    "T_workspace_camera": [[1, 0, 0, 99.0], [0, 1, 0, -99.0], [0, 0, 1, 99.0], [0, 0, 0, 1]],
}
STORED = {
    "name": "side",
    "workspace": "left",
    "width": 800,
    "height": 600,
    "K": [[700.0, 0, 410.0], [0, 700.0, 290.0], [0, 0, 1]],
    "dist": [-0.1, 0.02, 0.0, 0.0, 0.0],
    "T_workspace_camera": [[1, 0, 0, 0.5], [0, -1, 0, 0.2], [0, 0, -1, 1.5], [0, 0, 0, 1]],
}


def _send(url: str, form: dict[str, Any]) -> requests.Response:
    """A capture form as multipart, the way schemathesis sends one (JSON parts as text)."""
    files: list[tuple[str, Any]] = []
    for key, value in form.items():
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, Binary | bytes):
                data = item.data if isinstance(item, Binary) else item
                files.append((key, ("image.png", data, "image/png")))
            else:
                text = json.dumps(item) if isinstance(item, dict) else str(item)
                files.append((key, (None, text)))
    return requests.post(url, files=files, headers=AUTH, timeout=120)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = LiveServer(tmp_path_factory.mktemp("shows-tags") / "data", env={"MUJOCO_GL": "egl"})
    server.start(timeout_s=120)
    try:
        yield server
    finally:
        server.stop()


@pytest.mark.parametrize(
    ("form", "field"),
    [
        ({"image": [b"not a png"], "camera_params": WILD_PARAMS, "tag_map": TAG_MAP}, "image"),
        ({"stream": "0", "camera_params": WILD_PARAMS, "tag_map": TAG_MAP}, "stream"),
        ({"image": [b"", b""], "camera": ["side"]}, "image"),
        ({"stream": "no-such-file", "camera": ["side", "side"]}, "stream"),
        ({"twin_camera": ["no/such"], "width": 16, "tag_map": TAG_MAP}, "twin_camera"),
        # schemathesis's examples phase: every part's example at once, across the oneOf.
        (
            {
                "image": [b"x"],
                "stream": "0",
                "camera": ["side"],
                "camera_params": WILD_PARAMS,
                "twin_camera": ["left_arm/overhead"],
            },
            "twin_camera",
        ),
    ],
    ids=["image+params", "stream+params", "image+stored", "stream+stored", "twin", "all"],
)
def test_a_capture_form_projected_onto_shows_tags_is_accepted(
    served: LiveServer, monkeypatch: pytest.MonkeyPatch, form: dict[str, Any], field: str
) -> None:
    monkeypatch.setenv("REPLICA_FUZZ_AUTHORIZATION", AUTH["Authorization"])
    api = f"{served.url}/api/v1"
    assert requests.put(f"{api}/workspaces/left/tags", json=TAG_MAP, headers=AUTH).ok
    r = requests.put(f"{api}/cameras/side", json=STORED, headers=AUTH)
    assert r.status_code in (200, 201), r.text
    url = f"{api}/workspaces/left/capture?dry_run=true"
    r = _send(url, form)
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text
    doc = requests.get(f"{served.url}/openapi.json", timeout=30).json()
    schema = doc["paths"][CAPTURE]["post"]["requestBody"]["content"]["multipart/form-data"]
    projected = schema_rules.project(
        schema["schema"], copy.deepcopy(form), doc, {"name": "left"}, api
    )
    # Still schema-valid: schemathesis revalidates a body a hook changed, and counts an
    # invalid one as a negative case (which the server must then refuse).
    validator = jsonschema_rs.Draft202012Validator(
        {**schema["schema"], "components": doc["components"]}
    )
    assert [e.message for e in validator.iter_errors(json.loads(json.dumps(projected)))] == []
    r = _send(url, projected)
    assert r.status_code == 200, r.text
    assert r.json()["changes"], r.text
