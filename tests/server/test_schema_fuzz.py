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
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.app import create_app
from server.settings import load_settings
from tests.server.conftest import REPO, TOKEN, LiveServer

ROLES = ("observer", "operator", "admin")
EXAMPLES = int(os.environ.get("REPLICA_FUZZ_EXAMPLES", "100"))


def _accounts(data_dir: Path) -> dict[str, tuple[str, str]]:
    """An account of each role with two API tokens (one for the run, one for the run of
    revoke_token), made in the database before the server starts (as `replica users add`
    would)."""
    app = create_app(load_settings(data_dir=data_dir, ui=False, loop=False, api_token=TOKEN))
    svc, sec = app.state.services, app.state.security
    svc.store.open()
    sec.open()
    try:
        tokens = {}
        for role in ROLES:
            sec.accounts.add(f"fuzz-{role}", role, None)
            tokens[role] = tuple(
                sec.accounts.create_token(f"fuzz-{role}", label)[1] for label in ("fuzz", "spare")
            )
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


def cases(report_dir: Path) -> int:
    """How many requests the run sent (its "N generated")."""
    n = 0
    for path in report_dir.glob("*.ndjson"):
        for line in path.read_text().splitlines():
            event = json.loads(line).get("ScenarioFinished")
            if event is not None:
                n += len(event["recorder"].get("interactions", {}))
    return n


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


def st_run(
    server: LiveServer, token: str, report: Path, *select: str
) -> subprocess.CompletedProcess[str]:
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
        f"Authorization: Bearer {token}",
        *select,
        "--report",
        "ndjson",
        "--report-dir",
        str(report),
    ]
    env = {
        **os.environ,
        "SCHEMATHESIS_HOOKS": "tests.server.schema_rules",
        "REPLICA_FUZZ_AUTHORIZATION": f"Bearer {token}",
        "PYTHONPATH": str(REPO),
    }
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=3600)


# Parametrised in this order on purpose: the admin's run deletes and rewrites, so it comes last.
@pytest.mark.slow
@pytest.mark.timeout(1800)  # a role's run takes minutes (the default cap is 300 s)
@pytest.mark.parametrize("role", ROLES)
def test_schemathesis_finds_no_failure_as_each_role(
    role: str, fuzzed: tuple[LiveServer, dict], tmp_path: Path
) -> None:
    server, tokens = fuzzed
    main, spare = tokens[role]
    t0 = time.monotonic()
    # Every operation; revoke_token after the rest, in a run of its own with the account's
    # second token: revoking the token a run uses would turn the rest of that run into 401s.
    runs = [
        (
            tmp_path / "all",
            st_run(server, main, tmp_path / "all", "--exclude-operation-id", "revoke_token"),
        ),
        (
            tmp_path / "revoke",
            st_run(server, spare, tmp_path / "revoke", "--include-operation-id", "revoke_token"),
        ),
    ]
    found: Counter[tuple[str, str, int, str]] = Counter()
    for report, _ in runs:
        found.update(failures(report))
    by_check = Counter(check for check, *_ in found.elements())
    # The per-role line of the table in docs/testing.md (shown with -s).
    print(
        f"\nschema fuzz {role}: {sum(cases(r) for r, _ in runs)} requests, failures "
        f"{dict(by_check) or 0}, {time.monotonic() - t0:.0f} s"
    )
    listing = "\n".join(f"{n} x {k}" for k, n in sorted(found.items(), key=str))
    out = "".join(run.stdout[-3000:] for _, run in runs)
    assert not found, f"{role}: schemathesis failures\n{listing}\n{out}"
    for _, run in runs:
        assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
