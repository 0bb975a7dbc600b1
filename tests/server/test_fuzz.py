"""Property-based API fuzz with schemathesis against the app's own OpenAPI schema:
no 5xx, every response matches its documented status, content type and schema."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from server.app import create_app
from tests.server.conftest import AUTH, LEFT, RIGHT, make_settings

# The schema is read at collection time, so the app exists then; its store opens (and gets
# a small fixture cell) only when the tests run.
_DATA = Path(tempfile.mkdtemp(prefix="replica-fuzz-"))
APP = create_app(make_settings(_DATA))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def _open_store():
    svc = APP.state.services
    svc.store.open()
    for name, robot, kps in (("left", "left_arm", LEFT), ("right", "right_arm", RIGHT)):
        keypoints = [{"name": k, "position": p} for k, p in kps.items()]
        svc.workspaces.create(name, robot, "workspace", keypoints)
    record = svc.maps.create("left", "right", "rdiff")
    svc.teleop.assign_map("right_arm", record.id)
    yield
    svc.store.close()
    shutil.rmtree(_DATA, ignore_errors=True)


# Excluded, with reasons: schema-valid but meaningless input (a zero quaternion, a target
# outside the box, two workspaces sharing no keypoint) is rightly refused with 4xx, which JSON
# Schema cannot express (positive_data_acceptance); unknown query parameters are ignored, as
# FastAPI does, and the fixed Authorization header defeats the "missing header" negative
# cases (negative_data_rejection). Bad bodies are covered by the explicit 422 tests.
EXCLUDED = [
    schemathesis.checks.positive_data_acceptance,
    schemathesis.checks.negative_data_rejection,
]
FUZZ = settings(
    max_examples=4,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)


@schema.parametrize()
@FUZZ
def test_api_conforms_to_its_schema(case):
    case.call_and_validate(headers=dict(AUTH), excluded_checks=EXCLUDED)  # it mutates them


@pytest.mark.slow
@schema.parametrize()
@settings(FUZZ, max_examples=150, derandomize=False)
def test_api_conforms_to_its_schema_thoroughly(case):
    case.call_and_validate(headers=dict(AUTH), excluded_checks=EXCLUDED)  # it mutates them
