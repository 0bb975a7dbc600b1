"""schemathesis's own runner (`st run --checks all`, every phase: examples, coverage, fuzzing,
stateful) against a real `replica serve` with its control loop, once as an account of each
role. It must find nothing: no schema-valid request refused (ST202), no created resource
missing afterwards (ST302), no 5xx, no response off its schema. The schema's `x-replica-*`
rules are honoured through tests/server/schema_rules.py (docs/api.md). Slow (minutes per role):
`.venv/bin/python -m pytest -m slow tests/server/test_schema_fuzz.py`; docs/testing.md.
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.app import create_app
from server.settings import load_settings
from tests.server.conftest import REPO, TOKEN, LiveServer

ROLES = ("observer", "operator", "admin")
EXAMPLES = int(os.environ.get("REPLICA_FUZZ_EXAMPLES", "100"))


def _accounts(data_dir: Path) -> dict[str, str]:
    """An account and an API token of each role, made in the database before the server
    starts (as `replica users add` would)."""
    app = create_app(load_settings(data_dir=data_dir, ui=False, loop=False, api_token=TOKEN))
    svc, sec = app.state.services, app.state.security
    svc.store.open()
    sec.open()
    try:
        tokens = {}
        for role in ROLES:
            sec.accounts.add(f"fuzz-{role}", role, None)
            tokens[role] = sec.accounts.create_token(f"fuzz-{role}", "fuzz")[1]
        return tokens
    finally:
        sec.close()
        svc.store.close()


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[LiveServer, dict]]:
    data = tmp_path_factory.mktemp("schema-fuzz") / "data"
    tokens = _accounts(data)
    # The demo workspaces give the fuzzer something to find; the loop makes teleop answer.
    server = LiveServer(data, env={"REPLICA_LOGIN_MAX_FAILURES": "1000", "MUJOCO_GL": "egl"})
    server.args.remove("--no-loop")
    server.start(timeout_s=120)
    try:
        yield server, tokens
    finally:
        server.stop()


def failures(report_dir: Path) -> Counter[tuple[str, str, int, str]]:
    """(check, operation, status, response excerpt) of every failed check in the run."""
    found: Counter[tuple[str, str, int, str]] = Counter()
    for path in report_dir.glob("*.ndjson"):
        for line in path.read_text().splitlines():
            event = json.loads(line).get("ScenarioFinished")
            if event is None:
                continue
            rec = event["recorder"]
            for case_id, checks in rec.get("checks", {}).items():
                for check in checks:
                    if check["status"] != "failure":
                        continue
                    response = rec["interactions"].get(case_id, {}).get("response") or {}
                    body = response.get("content") or {}
                    if isinstance(body, dict) and "$base64" in body:
                        body = base64.b64decode(body["$base64"]).decode(errors="replace")
                    key = (check["name"], rec["label"], response.get("status_code"), str(body))
                    found[(key[0], key[1], key[2], key[3][:160])] += 1
    return found


# Parametrised in this order on purpose: the admin's run deletes and rewrites, so it comes last.
@pytest.mark.slow
@pytest.mark.timeout(1800)  # a role's run takes minutes (the default cap is 300 s)
@pytest.mark.parametrize("role", ROLES)
def test_schemathesis_finds_no_failure_as_each_role(
    role: str, fuzzed: tuple[LiveServer, dict], tmp_path: Path
) -> None:
    server, tokens = fuzzed
    report = tmp_path / "report"
    cmd = [
        str(Path(sys.executable).with_name("st")),
        "run",
        f"{server.url}/openapi.json",
        "--checks",
        "all",
        "--max-examples",
        str(EXAMPLES),
        "--seed",
        "1",
        "--workers",
        "1",
        "--header",
        f"Authorization: Bearer {tokens[role]}",
        # Revoking the fuzzing token itself would turn the rest of the run into 401s.
        "--exclude-operation-id",
        "revoke_token",
        "--report",
        "ndjson",
        "--report-dir",
        str(report),
    ]
    env = {
        **os.environ,
        "SCHEMATHESIS_HOOKS": "tests.server.schema_rules",
        "REPLICA_FUZZ_AUTHORIZATION": f"Bearer {tokens[role]}",
        "PYTHONPATH": str(REPO),
    }
    run = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=3600)
    found = failures(report)
    listing = "\n".join(f"{n} x {k}" for k, n in sorted(found.items(), key=str))
    assert not found, f"{role}: schemathesis failures\n{listing}\n{run.stdout[-4000:]}"
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
