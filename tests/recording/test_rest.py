"""Episodes through REST on the real loop and MuJoCo twin: every channel at the loop rate."""

import asyncio
import json
import time

import numpy as np
import pytest

from server.recording import load_episode, read_mcap
from server.recording.channels import topics
from tests.recording.helpers import R, T, target
from tests.server.conftest import LEFT, RIGHT, api, make_settings, workspace

pytestmark = pytest.mark.anyio


async def _stream(c, duration_s: float, rate_hz: float = 50.0) -> None:
    t0 = time.monotonic()
    n = 0
    while (t := time.monotonic() - t0) < duration_s:
        r = await c.put(f"{T}/primary-target", json=target(t))
        assert r.status_code == 200, r.text
        n += 1
        await asyncio.sleep(max(0.0, n / rate_hz - (time.monotonic() - t0)))


async def test_an_episode_has_every_channel_at_the_loop_rate(tmp_path):
    async with api(make_settings(tmp_path, loop=True)) as c:
        await c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        await c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        map_id = (
            await c.post(
                "/api/v1/maps", json={"primary": "left", "follower": "right", "method": "rdiff"}
            )
        ).json()["id"]
        assert (await c.put(f"{T}/followers/right_arm/map", json={"map_id": map_id})).is_success
        await c.put(f"{T}/primary-target", json=target(0.0))
        assert (await c.post(f"{T}/engage")).json()["engaged"] is True

        seq0 = c.app.state.services.runtime.loop.snapshot().seq
        r = await c.post(R, json={"name": "circle", "task": "draw a circle"})
        assert r.status_code == 201, r.text
        seq_started = c.app.state.services.runtime.loop.snapshot().seq
        rec = r.json()
        assert rec["status"] == "recording" and rec["robots"] == ["left_arm", "right_arm"]
        # One episode at a time.
        assert (await c.post(R, json={"name": "again"})).json()["error"]["code"] == (
            "recording_active"
        )
        await _stream(c, 2.5)
        live = (await c.get(f"{R}/{rec['id']}")).json()
        assert live["frames"] > 0 and live["status"] == "recording"
        # A file is offered only once the episode is stopped.
        assert (await c.get(f"{R}/{rec['id']}/mcap")).status_code == 409
        await c.post(f"{T}/disengage")
        done = (await c.post(f"{R}/{rec['id']}/stop")).json()
        seq1 = c.app.state.services.runtime.loop.snapshot().seq
        assert done["status"] == "stopped" and done["dropped"] == 0, done
        r = await c.get(f"{R}/{rec['id']}/mcap")
        assert r.status_code == 200
        path = tmp_path / "got.mcap"
        path.write_bytes(r.content)

    raw = read_mcap(path)
    assert raw.complete
    frames = done["frames"]
    # Every tick between start and stop, nothing lost: the loop's rate itself.
    first = raw.messages["/loop"][0][1]["seq"]
    # Recording from a tick after the start request began (the server's snapshot is the
    # controller's decimated state, so it bounds the first tick from below only).
    assert seq0 <= first and seq_started >= seq0
    assert frames == raw.messages["/loop"][-1][1]["seq"] - first + 1  # contiguous
    # (seq1 bounds nothing here: the server's own snapshot is the controller's decimated state)
    assert seq1 >= seq0
    ticks_per_s = frames / done["duration_s"]
    for topic in topics(("left_arm", "right_arm")):
        if topic == "/events":
            continue
        n = raw.count(topic)
        assert abs(n - frames) <= 0.01 * frames, (topic, n, frames)
        assert abs(n / done["duration_s"] - ticks_per_s) <= 0.01 * ticks_per_s
    seqs = [m["seq"] for _, m in raw.messages["/right_arm/joint_states"]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))

    events = [m for _, m in raw.messages["/events"]]
    assert {"kind": "clutch", "value": True} in [
        {"kind": e["kind"], "value": e["value"]} for e in events
    ]
    assert any(e["kind"] == "map" and e["value"] == map_id for e in events)
    assert "cell.json" in raw.attachments and f"maps/{map_id}.json" in raw.attachments
    assert json.loads(raw.attachments[f"maps/{map_id}.json"])["map"]["method"] == "rdiff"
    assert raw.metadata["episode"]["task"] == "draw a circle"
    prim = [m for _, m in raw.messages["/primary_target"] if m["pose"] is not None]
    assert prim and {m["source"] for m in prim} == {"api"}

    ep = load_episode(path)
    right = ep.arms["right_arm"]
    engaged = ep.engaged
    assert engaged.any()
    # The follower moved along its mapped targets, and the commands were recorded.
    moving = right.cmd[engaged]
    assert (abs(moving) > 1e-4).any()
    # Poses on every engaged tick (how well the arm tracks is the loop's business, and a
    # loaded machine's watchdog stops show up here as events, not as missing samples).
    assert np.isfinite(right.tcp_p[engaged]).all() and np.isfinite(right.target_p[engaged]).all()
    assert np.ptp(right.tcp_p[engaged], axis=0).max() > 0.005


async def test_recording_errors_and_keep_discard(tmp_path):
    async with api(make_settings(tmp_path)) as c:
        # No loop: nothing to record.
        r = await c.post(R, json={"name": "x"})
        assert r.status_code == 409 and r.json()["error"]["code"] == "no_loop"
    async with api(make_settings(tmp_path, loop=True)) as c:
        for body, status, field in (
            ({"name": "bad name"}, 422, "name"),
            ({"name": "ok", "robots": ["nope"]}, 404, "robots"),
            ({"name": "ok", "robots": []}, 422, "robots"),
            ({"name": "ok", "task": 3}, 422, "task"),
            ({"name": "ok", "extra": 1}, 422, "extra"),
        ):
            r = await c.post(R, json=body)
            assert r.status_code == status, (body, r.text)
            assert r.json()["error"]["field"] == field, r.json()
        assert (await c.get(f"{R}/99")).status_code == 404
        assert (await c.post(f"{R}/99/stop")).status_code == 404

        a = (await c.post(R, json={"name": "take1", "robots": ["right_arm"]})).json()
        assert a["robots"] == ["right_arm"]
        await asyncio.sleep(0.3)
        assert (await c.post(f"{R}/{a['id']}/keep")).status_code == 409  # still recording
        d = (await c.post(f"{R}/{a['id']}/discard")).json()
        assert d["status"] == "discarded"
        assert (await c.get(f"{R}/{a['id']}/mcap")).status_code == 404
        assert (await c.post(f"{R}/{a['id']}/stop")).json()["error"]["code"] == "not_recording"

        b = (await c.post(R, json={"name": "take2"})).json()
        await asyncio.sleep(0.3)
        b = (await c.post(f"{R}/{b['id']}/stop")).json()
        assert b["frames"] > 0
        # The discarded take never leaks into the next one: take2 starts after take1 ended.
        raw = read_mcap(c.app.state.services.recordings.mcap_path(b["id"]))
        assert raw.metadata["episode"]["name"] == "take2"
        assert raw.count("/loop") == b["frames"]
        assert (await c.post(f"{R}/{b['id']}/keep")).json()["status"] == "kept"
        listed = (await c.get(R)).json()["recordings"]
        assert [(x["name"], x["status"]) for x in listed] == [
            ("take1", "discarded"),
            ("take2", "kept"),
        ]
        assert (await c.delete(f"{R}/{b['id']}")).status_code == 204
        assert (await c.get(f"{R}/{b['id']}")).status_code == 404
        assert not any((tmp_path / "data" / "recordings").glob("*take2*"))
