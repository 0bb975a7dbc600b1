"""The schema's `x-replica-*` rules: each is documented, honoured by the fuzz harness, and
means what the server does (a body breaking it is refused; the harness's projection of it is
accepted)."""

from __future__ import annotations

import copy
import re
from typing import Any

import pytest

from server import schemas
from tests.server import schema_rules
from tests.server.conftest import REPO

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
