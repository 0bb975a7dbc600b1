"""The target PUT and the e-stop POST answered by `server.hot_routes.HotRoutes` (the app with
a real controller child process): the same authentication, roles, audit entries, bodies and
errors as the app's own routes, and which of the two answered each request."""

from __future__ import annotations

import orjson
import pytest

from server.accounts import Role
from server.hot_routes import HotRoutes
from tests.server.conftest import AUTH, api, make_settings

pytestmark = pytest.mark.anyio

T = "/api/v1/teleop"
HOME = [0.6, 0.3, 1.15]
DOWN = [0.0, 1.0, 0.0, 0.0]
PASSWORD = "correct horse battery"


def _hot(app) -> HotRoutes:
    layer = app.middleware_stack
    while not isinstance(layer, HotRoutes):
        layer = layer.app
    return layer


async def test_hot_routes_answer_as_the_app_does(tmp_path):
    settings = make_settings(tmp_path, loop=True, controller={"in_process": False})
    async with api(settings, headers={}) as c:
        accounts = c.app.state.security.accounts
        who = {}
        for role in Role:
            accounts.add(f"{role.value}-1", role, PASSWORD)
            token = accounts.create_token(f"{role.value}-1", "")[1]
            who[role] = {"Authorization": f"Bearer {token}"}
        assert c.app.state.services.teleop.loop.answers_after_effect

        def counts() -> tuple[int, int]:
            hot = _hot(c.app)  # built with the app's first request
            return hot.answered, hot.passed

        op = who[Role.OPERATOR]
        body = {"position": HOME, "wxyz": DOWN}

        # Answered here: the state after the target, as the app's model has it.
        r = await c.put(f"{T}/primary-target", json=body, headers=op)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "application/json"
        state = r.json()
        assert state["primary_target"] == {"position": HOME, "wxyz": DOWN}
        assert set(state) == {
            "engaged", "estop", "fault", "loop", "robots", "primary_target", "stamp_s", "seq"
        }  # fmt: skip
        assert set(state["robots"]) == {"left_arm", "right_arm"}
        assert counts() == (1, 0)
        # The GET of the app answers the same shape.
        assert set((await c.get(f"{T}/state", headers=op)).json()) == set(state)

        # A refusal of the service, answered here with the app's error body.
        r = await c.put(f"{T}/primary-target", json={"position": [9, 0, 1]}, headers=op)
        assert r.status_code == 422, r.text
        err = r.json()["error"]
        assert err["code"] == "outside_workspace" and err["field"] == "position"
        assert counts() == (2, 0)

        # What the app must answer is passed on with its body: the model's refusal names
        # the field, a missing or wrong credential is the app's 401, a role short of it 403.
        passed = [
            ({"position": [0.6, 0.3]}, op, 422, "position"),
            ({"position": HOME, "extra": 1}, op, 422, "extra"),
            ({"position": [True, 0.3, 1.1]}, op, 422, "position.0"),
            (body, {}, 401, None),
            (body, {"Authorization": "Bearer wrong-token-0000000000"}, 401, None),
            (body, {"Authorization": f"Basic {AUTH['Authorization'].split()[1]}"}, 401, None),
            (body, who[Role.OBSERVER], 403, None),
        ]
        codes = {401: "unauthorized", 403: "forbidden", 422: "validation_error"}
        for i, (sent, headers, status, field) in enumerate(passed, start=1):
            r = await c.put(f"{T}/primary-target", json=sent, headers=headers)
            assert r.status_code == status, (sent, headers, r.text)
            err = r.json()["error"]
            assert err["code"] == codes[status] and err["field"] == field, r.text
            assert counts() == (2, i), (sent, headers)
        # A body sent without a JSON content type is no JSON to the app either.
        r = await c.put(f"{T}/primary-target", content=orjson.dumps(body), headers=op)
        assert r.status_code == 422, r.text
        assert counts() == (2, len(passed) + 1)
        as_json = {**op, "Content-Type": "application/json"}
        r = await c.put(f"{T}/primary-target", content=b"{not json", headers=as_json)
        assert r.status_code == 422 and r.json()["error"]["field"] == "body", r.text
        assert r.json()["error"]["message"].startswith("body: not valid JSON ("), r.text

        # A session's writes count only from a page of this server (the app's 403 otherwise).
        r = await c.post("/api/v1/login", json={"name": "operator-1", "password": PASSWORD})
        assert r.status_code == 200
        answered, passed_n = counts()
        r = await c.put(f"{T}/primary-target", json=body)
        assert r.status_code == 403 and "origin" in r.json()["error"]["message"]
        r = await c.put(f"{T}/primary-target", json=body, headers={"Origin": "http://replica"})
        assert r.status_code == 200, r.text
        assert counts() == (answered + 1, passed_n + 1)
        await c.post("/api/v1/logout", headers={"Origin": "http://replica"})

        # The e-stop: an observer may press it; the arms are stopped in the answer.
        r = await c.post(f"{T}/estop", headers=who[Role.OBSERVER])
        assert r.status_code == 200 and r.json()["estop"] is True, r.text
        assert r.json()["engaged"] is False
        r = await c.put(f"{T}/primary-target", json=body, headers=op)
        assert r.status_code == 409 and r.json()["error"]["code"] == "estop_active", r.text
        answered, passed_n = counts()
        assert (await c.post(f"{T}/estop")).status_code == 401
        assert counts() == (answered, passed_n + 1)
        assert (await c.post(f"{T}/reset", headers=op)).status_code == 200

        # Audited as the app audits: one entry per change of the target's source (a session
        # of the same account from the same client is the same source), the e-stop with its
        # outcome, refusals as denied.
        page = (await c.get("/api/v1/audit?limit=100", headers=who[Role.ADMIN])).json()
        got = [(e["account"], e["action"], e["outcome"]) for e in reversed(page["entries"])]
        assert got == [
            ("operator-1", "target_source", "ok"),
            ("observer-1", "target_source", "denied"),
            ("operator-1", "login", "ok"),
            ("operator-1", "logout", "ok"),
            ("observer-1", "estop", "ok"),
            ("operator-1", "reset", "ok"),
        ], got


def test_the_stream_takes_commands_from_operators_only_and_audits_them(tmp_path):
    """The WebSocket input is held to the REST routes' roles: an observer's target, clutch
    and gripper messages are refused (and audited as denied); an operator's are audited."""
    import json

    from starlette.testclient import TestClient

    from server.app import create_app

    with TestClient(create_app(make_settings(tmp_path))) as c:
        accounts = c.app.state.security.accounts
        tokens = {}
        for role in (Role.OBSERVER, Role.OPERATOR):
            accounts.add(f"{role.value}-1", role, PASSWORD)
            tokens[role] = accounts.create_token(f"{role.value}-1", "")[1]
        sent = [
            {"type": "target", "position": HOME, "wxyz": DOWN, "seq": 1},
            {"type": "clutch", "engaged": True},
            {"type": "clutch", "engaged": False},
        ]

        def errors_for(role: Role) -> list[dict]:
            url = f"/api/v1/stream?token={tokens[role]}"
            with c.websocket_connect(url) as ws:
                for msg in sent:
                    ws.send_text(json.dumps(msg))
                # A gripper message with no loop is refused by the service: the answer of
                # the last message, after which every earlier one has been handled.
                ws.send_text(json.dumps({"type": "gripper", "robot": "left_arm", "closure": 0}))
                replies = []
                while True:
                    reply = json.loads(ws.receive_text())
                    if reply["type"] == "error":
                        replies.append(reply)
                        if reply["for"] == "gripper":
                            return replies

        refused = errors_for(Role.OBSERVER)
        assert [(e["for"], e["code"]) for e in refused] == [
            ("target", "forbidden"),
            ("clutch", "forbidden"),
            ("clutch", "forbidden"),
            ("gripper", "forbidden"),
        ], refused
        assert "observer-1' is observer; this needs operator" in refused[0]["message"]
        assert c.get(f"{T}/state", headers=AUTH).json()["primary_target"] is None

        allowed = errors_for(Role.OPERATOR)
        assert [(e["for"], e["code"]) for e in allowed] == [("gripper", "no_loop")], allowed
        state = c.get(f"{T}/state", headers=AUTH).json()
        assert state["primary_target"]["position"] == HOME and state["engaged"] is False

        page = c.get("/api/v1/audit?limit=100", headers=AUTH).json()
        got = [(e["account"], e["action"], e["outcome"]) for e in reversed(page["entries"])]
        assert got == [
            ("observer-1", "target_source", "denied"),
            ("observer-1", "engage", "denied"),
            ("observer-1", "disengage", "denied"),
            ("observer-1", "gripper", "denied"),
            ("operator-1", "target_source", "ok"),
            ("operator-1", "engage", "ok"),
            ("operator-1", "disengage", "ok"),
            ("operator-1", "gripper", "failed: gripper: no control loop runs (start with --loop)"),
        ], got
        ws_entry = next(e for e in page["entries"] if e["action"] == "target_source")
        assert ws_entry["detail"].startswith("ws (before: none")
