"""Accounts, roles, tokens, sessions, login limits and the audit trail, through the real app
(real SQLite, real scrypt, real cookies)."""

from __future__ import annotations

import time

import pytest

from server.accounts import Accounts, Role, verify_password
from server.auth import LoginLimiter
from tests.server.conftest import AUTH, LEFT, RIGHT, api, make_settings, workspace

pytestmark = pytest.mark.anyio
PASSWORD = "correct horse battery"

# The role each operation needs (the specification, written out; not read from the code).
NEEDS = {
    "list_workspaces": Role.OBSERVER,
    "get_workspace": Role.OBSERVER,
    "create_workspace": Role.ADMIN,
    "replace_workspace": Role.ADMIN,
    "delete_workspace": Role.ADMIN,
    "upsert_keypoint": Role.ADMIN,
    "delete_keypoint": Role.ADMIN,
    "get_tag_map": Role.OBSERVER,
    "put_tag_map": Role.ADMIN,
    "delete_tag_map": Role.ADMIN,
    "capture_keypoints": Role.ADMIN,
    "list_cameras": Role.OBSERVER,
    "get_camera": Role.OBSERVER,
    "create_camera": Role.ADMIN,
    "put_camera": Role.ADMIN,
    "delete_camera": Role.ADMIN,
    "list_maps": Role.OBSERVER,
    "get_map": Role.OBSERVER,
    "evaluate_map": Role.OBSERVER,
    "create_map": Role.OPERATOR,
    "refit_map": Role.OPERATOR,
    "delete_map": Role.OPERATOR,
    "get_teleop_state": Role.OBSERVER,
    "estop": Role.OBSERVER,
    "set_primary_target": Role.OPERATOR,
    "engage": Role.OPERATOR,
    "disengage": Role.OPERATOR,
    "reset": Role.OPERATOR,
    "assign_follower_map": Role.OPERATOR,
    "get_me": Role.OBSERVER,
    "logout": Role.OBSERVER,
    "create_token": Role.OBSERVER,
    "list_tokens": Role.OBSERVER,
    "get_token": Role.OBSERVER,
    "revoke_token": Role.OBSERVER,
    "list_audit": Role.ADMIN,
    "get_cell": Role.OBSERVER,
    "start_recording": Role.OPERATOR,
    "list_recordings": Role.OBSERVER,
    "get_recording": Role.OBSERVER,
    "stop_recording": Role.OPERATOR,
    "keep_recording": Role.OPERATOR,
    "discard_recording": Role.OPERATOR,
    "delete_recording": Role.OPERATOR,
    "get_recording_mcap": Role.OBSERVER,
}


def _concrete(path: str) -> str:
    for key, value in (("{name}", "left"), ("{keypoint}", "red"), ("{id}", "999")):
        path = path.replace(key, value)
    return path.replace("{robot}", "right_arm").replace("{rec_id}", "999")


async def _accounts(c) -> dict[Role, dict[str, str]]:
    """One account per role, each with an API token: role -> Authorization header."""
    accounts: Accounts = c.app.state.security.accounts
    headers = {}
    for role in Role:
        accounts.add(f"{role.value}-1", role, PASSWORD)
        _, token = accounts.create_token(f"{role.value}-1", "tests")
        headers[role] = {"Authorization": f"Bearer {token}"}
    return headers


async def test_every_route_checks_the_role(tmp_path):
    async with api(make_settings(tmp_path)) as c:
        who = await _accounts(c)
        paths = c.app.openapi()["paths"]
        ops = {
            op["operationId"]: (method.upper(), path)
            for path, methods in paths.items()
            if path.startswith("/api/v1") and path != "/api/v1/login"
            for method, op in methods.items()
        }
        assert set(ops) == set(NEEDS), set(ops) ^ set(NEEDS)
        for op_id, (method, path) in sorted(ops.items()):
            for role in Role:
                r = await c.request(method, _concrete(path), headers=who[role], json={})
                if role.allows(NEEDS[op_id]):
                    assert r.status_code not in (401, 403), (op_id, role, r.status_code, r.text)
                else:
                    assert r.status_code == 403, (op_id, role, r.status_code)
                    body = r.json()["error"]
                    assert body["code"] == "forbidden" and NEEDS[op_id].value in body["message"]


async def test_tokens_authenticate_as_their_account_until_revoked(tmp_path):
    async with api(make_settings(tmp_path), headers={}) as c:
        c.app.state.security.accounts.add("olga", "operator", PASSWORD)
        r = await c.post("/api/v1/login", json={"name": "olga", "password": PASSWORD})
        assert r.status_code == 200
        origin = {"Origin": "http://replica"}
        r = await c.post("/api/v1/tokens", json={"label": "frontend"}, headers=origin)
        assert r.status_code == 201, r.text
        token, tid = r.json()["token"], r.json()["id"]
        assert r.headers["location"] == f"/api/v1/tokens/{tid}"
        c.cookies.clear()
        mine = {"Authorization": f"Bearer {token}"}
        me = (await c.get("/api/v1/me", headers=mine)).json()
        assert me == {"name": "olga", "role": "operator", "via": "token", "expires_at": None}
        assert (await c.post("/api/v1/teleop/engage", headers=mine)).status_code == 200
        listed = (await c.get("/api/v1/tokens", headers=mine)).json()["tokens"]
        assert [t["id"] for t in listed] == [tid] and "token" not in listed[0]
        # Stored hashed: the database never holds the token itself.
        with c.app.state.services.store.read() as conn:
            stored = [tuple(r) for r in conn.execute("SELECT * FROM api_tokens")]
        assert token not in repr(stored)
        r = await c.delete(f"/api/v1/tokens/{tid}", headers=mine)
        assert r.status_code == 200 and r.json()["revoked_at"] is not None
        assert (await c.get("/api/v1/me", headers=mine)).status_code == 401
        # Another account cannot see it; the admin can.
        c.app.state.security.accounts.add("omar", "operator", PASSWORD)
        _, other = c.app.state.security.accounts.create_token("omar", "")
        r = await c.get(f"/api/v1/tokens/{tid}", headers={"Authorization": f"Bearer {other}"})
        assert r.status_code == 404
        assert (await c.get(f"/api/v1/tokens/{tid}", headers=AUTH)).status_code == 200


async def test_login_session_cookie_origin_and_logout(tmp_path):
    async with api(make_settings(tmp_path, session_ttl_s=600), headers={}) as c:
        c.app.state.security.accounts.add("olga", "operator", PASSWORD)
        r = await c.post("/api/v1/login", json={"name": "olga", "password": "wrong password"})
        assert r.status_code == 401
        r = await c.post("/api/v1/login", json={"name": "olga", "password": PASSWORD})
        assert r.status_code == 200 and r.json()["role"] == "operator"
        cookie = r.headers["set-cookie"]
        for attribute in ("HttpOnly", "SameSite=strict", "Max-Age=600", "Path=/"):
            assert attribute.lower() in cookie.lower(), cookie
        assert "secure" not in cookie.lower()  # plain HTTP here; Secure under TLS
        assert (await c.get("/api/v1/teleop/state")).status_code == 200
        # A write with the cookie from another site (or no Origin at all) is refused.
        for headers in ({}, {"Origin": "http://evil.example"}):
            r = await c.post("/api/v1/teleop/engage", headers=headers)
            assert r.status_code == 403 and "origin" in r.json()["error"]["message"]
        here = {"Origin": "http://replica"}
        assert (await c.post("/api/v1/teleop/engage", headers=here)).status_code == 200
        secret = c.cookies["replica_session"]
        assert (await c.post("/api/v1/logout", headers=here)).status_code == 204
        assert (await c.get("/api/v1/teleop/state")).status_code == 401
        # The old cookie sent again at once (a browser that kept it): refused, not served from
        # the 2 s cache of looked-up secrets.
        c.cookies.clear()
        old = {"Cookie": f"replica_session={secret}"}
        assert (await c.get("/api/v1/teleop/state", headers=old)).status_code == 401
        # Forgetting a secret that was never cached is no error (two logouts at once).
        c.app.state.security.auth.forget("never-looked-up")


async def test_the_session_expires(tmp_path):
    async with api(make_settings(tmp_path, session_ttl_s=1.0), headers={}) as c:
        c.app.state.security.accounts.add("olga", "observer", PASSWORD)
        await c.post("/api/v1/login", json={"name": "olga", "password": PASSWORD})
        secret = c.cookies["replica_session"]
        c.cookies.clear()
        sent = {"Cookie": f"replica_session={secret}"}
        assert (await c.get("/api/v1/me", headers=sent)).status_code == 200
        time.sleep(1.1)
        # The server refuses it, whatever the browser keeps.
        assert (await c.get("/api/v1/me", headers=sent)).status_code == 401


async def test_failed_logins_are_rate_limited_per_client(tmp_path):
    settings = make_settings(tmp_path, login_max_failures=3, login_window_s=60)
    async with api(settings, headers={}) as c:
        c.app.state.security.accounts.add("olga", "observer", PASSWORD)
        for _ in range(3):
            r = await c.post("/api/v1/login", json={"name": "olga", "password": "guess-guess"})
            assert r.status_code == 401
        # Now even the right password is refused, with when to retry.
        r = await c.post("/api/v1/login", json={"name": "olga", "password": PASSWORD})
        assert r.status_code == 429 and r.json()["error"]["code"] == "too_many_requests"
        assert 1 <= int(r.headers["retry-after"]) <= 60


def test_the_login_limiter_counts_the_window_from_the_oldest_failure_and_a_login_clears_it():
    limiter = LoginLimiter(max_failures=2, window_s=60.0)
    limiter.failed("10.0.0.1")
    assert limiter.retry_after_s("10.0.0.1") == 0.0  # one failure of two allowed
    limiter.failed("10.0.0.1")
    assert 30.0 < limiter.retry_after_s("10.0.0.1") <= 60.0
    assert limiter.retry_after_s("10.0.0.2") == 0.0  # per client
    limiter.succeeded("10.0.0.1")
    limiter.failed("10.0.0.1")  # counted from zero again
    assert limiter.retry_after_s("10.0.0.1") == 0.0
    # The oldest failure still in the window decides when the client may retry: at most
    # 0.5 - 0.3 s after the second failure (0 once the first has left the window).
    short = LoginLimiter(max_failures=2, window_s=0.5)
    short.failed("10.0.0.3")
    time.sleep(0.3)
    short.failed("10.0.0.3")
    assert short.retry_after_s("10.0.0.3") <= 0.2


def test_passwords_are_scrypt_hashes(tmp_path):
    from server.accounts import hash_password

    stored = hash_password(PASSWORD)
    assert stored.startswith("scrypt$") and PASSWORD not in stored
    assert verify_password(PASSWORD, stored) and not verify_password(PASSWORD + "x", stored)
    assert hash_password(PASSWORD) != stored  # salted
    assert not verify_password(PASSWORD, None)


async def test_every_command_kind_is_audited_and_survives_a_restart(tmp_path):
    settings = make_settings(tmp_path)
    async with api(settings) as c:
        who = await _accounts(c)
        for name, robot, kps in (("left", "left_arm", LEFT), ("right", "right_arm", RIGHT)):
            assert (await c.post("/api/v1/workspaces", json=workspace(name, robot, kps))).is_success
        op = who[Role.OPERATOR]
        r = await c.post(
            "/api/v1/maps",
            json={"primary": "left", "follower": "right", "method": "rdiff"},
            headers=op,
        )
        map_id = r.json()["id"]
        T = "/api/v1/teleop"
        calls = [
            ("PUT", f"{T}/followers/right_arm/map", {"map_id": map_id}),
            ("POST", f"/api/v1/maps/{map_id}/refit", None),
            ("PUT", f"{T}/primary-target", {"position": [0.6, 0.3, 1.1]}),
            ("POST", f"{T}/engage", None),
            ("POST", f"{T}/disengage", None),
            ("POST", f"{T}/estop", None),
            ("POST", f"{T}/reset", None),
        ]
        for method, path, body in calls:
            r = await c.request(method, path, json=body, headers=op)
            assert r.status_code == 200, (path, r.text)
        # A second target from the same source is no new entry; an observer's E-STOP and
        # refused engage are.
        await c.put(f"{T}/primary-target", json={"position": [0.6, 0.3, 1.1]}, headers=op)
        assert (await c.post(f"{T}/estop", headers=who[Role.OBSERVER])).status_code == 200
        assert (await c.post(f"{T}/engage", headers=who[Role.OBSERVER])).status_code == 403
        assert (await c.get("/api/v1/audit", headers=op)).status_code == 403
    async with api(settings) as c:  # a restart: the entries are on disk
        page = (await c.get("/api/v1/audit?limit=1000")).json()
        entries = [e for e in page["entries"] if e["action"] not in ("fit_map",)]
        got = [(e["account"], e["action"], e["outcome"]) for e in reversed(entries)]
        assert got == [
            ("operator-1", "assign_map", "ok"),
            ("operator-1", "refit", "ok"),
            ("operator-1", "target_source", "ok"),
            ("operator-1", "engage", "ok"),
            ("operator-1", "disengage", "ok"),
            ("operator-1", "estop", "ok"),
            ("operator-1", "reset", "ok"),
            ("observer-1", "estop", "ok"),
            ("observer-1", "engage", "denied"),
        ], got
        assign = entries[-1]
        assert assign["client"].startswith("127.0.0.1") and assign["role"] == "operator"
        assert f'"map_id": {map_id}' in assign["detail"] or f'"map_id":{map_id}' in assign["detail"]
        assert assign["at"] > 0
        # Paging: newest first, `next_offset` walks the rest.
        first = (await c.get("/api/v1/audit?limit=2")).json()
        assert first["next_offset"] == 2 and len(first["entries"]) == 2
        assert first["entries"][0]["id"] > first["entries"][1]["id"]
