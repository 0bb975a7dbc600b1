"""The API fuzzed with schemathesis, every check on, as an account of each role: no 5xx,
responses as documented, and (with the exclusions below) schema-valid data accepted."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from server.app import create_app
from tests.server.conftest import LEFT, RIGHT, make_settings

_DATA = Path(tempfile.mkdtemp(prefix="replica-fuzz-roles-"))
APP = create_app(make_settings(_DATA, login_max_failures=1000))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)
TOKENS: dict[str, str] = {}


@pytest.fixture(scope="module", autouse=True)
def _open_store():
    svc, sec = APP.state.services, APP.state.security
    svc.store.open()
    sec.open()
    for name, robot, kps in (("left", "left_arm", LEFT), ("right", "right_arm", RIGHT)):
        keypoints = [{"name": k, "position": p} for k, p in kps.items()]
        svc.workspaces.create(name, robot, "workspace", keypoints)
    record = svc.maps.create("left", "right", "rdiff")
    svc.teleop.assign_map("right_arm", record.id)
    for role in ("observer", "operator", "admin"):
        sec.accounts.add(f"fuzz-{role}", role, None)
        TOKENS[role] = sec.accounts.create_token(f"fuzz-{role}", "fuzz")[1]
    yield
    sec.close()
    svc.store.close()
    shutil.rmtree(_DATA, ignore_errors=True)


EXCLUDED = [
    # What JSON Schema cannot say is refused with 422 naming the field: a quaternion's unit
    # norm, a rotation's orthonormality, a principal point inside the image, a target inside
    # the box, two workspaces sharing keypoints.
    schemathesis.checks.positive_data_acceptance,
    # The fixed Authorization header defeats the "missing header" negative cases, and
    # unknown query parameters are ignored (FastAPI).
    schemathesis.checks.negative_data_rejection,
]
FUZZ = settings(
    max_examples=3, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True
)


@pytest.mark.parametrize("role", ["observer", "operator", "admin"])
@schema.parametrize()
@FUZZ
def test_every_role_gets_documented_answers(case, role):
    if case.path == "/api/v1/tokens/{id}" and case.method == "DELETE":
        return  # revoking the fuzzing token itself would end the run
    headers = {"Authorization": f"Bearer {TOKENS[role]}"}
    case.call_and_validate(headers=headers, excluded_checks=EXCLUDED)
