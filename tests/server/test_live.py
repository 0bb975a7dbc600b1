"""Against a real `replica serve` subprocess over loopback HTTP."""

import asyncio
import json
import re
import signal
import time

import httpx
import numpy as np
import pytest
import websockets

from tests.capabilities import os_allows_nice
from tests.server.conftest import AUTH, LEFT, RIGHT, TOKEN, LiveServer, workspace


def test_serve_prints_urls_and_answers(live_server):
    out = "".join(live_server.output)
    assert re.search(r"REST http://127\.0\.0\.1:\d+/api/v1", out)
    assert "UI   off (--no-ui)" in out and "loop off (--no-loop)" in out
    assert "API token from REPLICA_API_TOKEN" in out and TOKEN not in out
    r = httpx.get(f"{live_server.url}/readyz", timeout=10)
    assert r.status_code == 200 and r.json()["ready"] is True
    assert httpx.get(f"{live_server.url}/docs", timeout=10).status_code == 200
    assert httpx.get(f"{live_server.url}/api/v1/workspaces", timeout=10).status_code == 401


def test_generated_token_is_printed_once(tmp_path):
    env = {"REPLICA_API_TOKEN": None}
    first = LiveServer(tmp_path / "d", "--no-demo", env=env).start()
    # SIGTERM shuts down gracefully; uvicorn then re-raises the signal, hence that status.
    assert first.stop() in (0, -signal.SIGTERM)
    assert "Application shutdown complete" in "".join(first.output)
    token = (tmp_path / "d" / "api_token").read_text().strip()
    assert f"API token {token}" in "".join(first.output)
    second = LiveServer(tmp_path / "d", "--no-demo", env=env).start()
    try:
        r = httpx.get(
            f"{second.url}/api/v1/workspaces",
            headers={"Authorization": f"Bearer {token}"},
            timeout=10,
        )
        assert r.status_code == 200
    finally:
        second.stop()
    assert token not in "".join(second.output)


def test_stream_sends_paced_states_and_checks_the_token(live_server):
    url = live_server.url.replace("http://", "ws://") + "/api/v1/stream"

    async def run():
        async with websockets.connect(url, additional_headers=AUTH) as ws:
            first = json.loads(await ws.recv())
            t0 = time.monotonic()
            n = 0
            while time.monotonic() - t0 < 2.0:
                json.loads(await asyncio.wait_for(ws.recv(), 5))
                n += 1
            return first, n / (time.monotonic() - t0)

    try:
        first, rate_hz = asyncio.run(run())
    except (websockets.exceptions.WebSocketException, TimeoutError) as exc:
        raise AssertionError(f"{exc}: {''.join(live_server.output)}") from exc
    assert first["type"] == "state"
    for key in ("engaged", "estop", "fault", "loop", "robots"):
        assert key in first
    # Paced at stream_rate_hz (50), never in bursts above it; how close to 50 it stays on a
    # busy machine is the benchmark's question, not this test's (a loaded 2-core run: ~25).
    assert 5 < rate_hz <= 50 * 1.2, rate_hz

    async def refused(**kw):
        with pytest.raises(websockets.exceptions.InvalidStatus):
            async with websockets.connect(url, **kw):
                pass

    asyncio.run(refused())
    asyncio.run(refused(additional_headers={"Authorization": "Bearer nope"}))
    # The right token under another scheme (the stream checks the header itself).
    for scheme in ("Basic", "Token", "X"):
        asyncio.run(refused(additional_headers={"Authorization": f"{scheme} {TOKEN}"}))

    async def header_token(value: str):
        async with websockets.connect(url, additional_headers={"Authorization": value}) as ws:
            return json.loads(await ws.recv())["type"]

    # The scheme is case-insensitive and may be followed by more than one space (RFC 9110).
    assert asyncio.run(header_token(f"bearer  {TOKEN}")) == "state"

    async def query_token():
        async with websockets.connect(f"{url}?token={TOKEN}") as ws:
            return json.loads(await ws.recv())["type"]

    assert asyncio.run(query_token()) == "state"


def test_twenty_concurrent_clients_mixing_fits_and_evaluations(live_server):
    base = f"{live_server.url}/api/v1"
    with httpx.Client(headers=AUTH, timeout=60) as c:
        assert (
            c.post(f"{base}/workspaces", json=workspace("left", "left_arm", LEFT)).status_code
            == 201
        )
        assert (
            c.post(f"{base}/workspaces", json=workspace("right", "right_arm", RIGHT)).status_code
            == 201
        )
        shared = c.post(
            f"{base}/maps", json={"primary": "left", "follower": "right", "method": "rdiff"}
        )
        shared_id = shared.json()["id"]
    rng = np.random.default_rng(7)
    offsets = rng.uniform(-0.03, 0.03, size=(20, 4, 3))

    async def one(i: int, client: httpx.AsyncClient) -> dict:
        kps = {
            k: (np.add(p, offsets[i, j])).round(6).tolist()
            for j, (k, p) in enumerate(RIGHT.items())
        }
        r = await client.post(f"{base}/workspaces", json=workspace(f"c{i}", f"arm{i}", kps))
        assert r.status_code == 201, r.text
        results = {"workspace": f"c{i}", "kps": kps, "maps": []}
        for round_ in range(2):
            if i % 2 == 0 or round_ == 1:
                method = "diff" if i % 3 == 0 else "rdiff"
                r = await client.post(
                    f"{base}/maps", json={"primary": "left", "follower": f"c{i}", "method": method}
                )
                assert r.status_code == 201, r.text
                results["maps"].append(r.json()["id"])
            for _ in range(10):
                p = rng.uniform([0.4, 0.1, 1.0], [0.8, 0.5, 1.3]).tolist()
                r = await client.post(f"{base}/maps/{shared_id}/evaluate", json={"position": p})
                assert r.status_code == 200, r.text
        return results

    async def run():
        async with httpx.AsyncClient(headers=AUTH, timeout=120) as client:
            return await asyncio.gather(*(one(i, client) for i in range(20)))

    results = asyncio.run(run())
    with httpx.Client(headers=AUTH, timeout=60) as c:
        maps = {m["id"]: m for m in c.get(f"{base}/maps").json()["maps"]}
        for res in results:
            ws = c.get(f"{base}/workspaces/{res['workspace']}").json()
            assert {k["name"]: k["position"] for k in ws["keypoints"]} == res["kps"]
            for map_id in res["maps"]:
                assert maps[map_id]["follower"] == res["workspace"]
                assert maps[map_id]["stale"] is False
    assert len(maps) == 1 + sum(len(r["maps"]) for r in results)


def test_the_event_loop_runs_ahead_of_the_host_and_fits_do_not(live_server):
    """serve's event loop thread (the e-stop's and the targets' path) gets nice -10 where the
    process may set it; the fit workers, started from it, go back to 0."""
    import os

    import psutil

    from server.commands.serve import EVENT_LOOP_NICE
    from server.fit_pool import FIT_NICE

    with httpx.Client(base_url=live_server.url, headers=AUTH, timeout=120) as c:
        c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
        c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
        r = c.post("/api/v1/maps", json={"primary": "left", "follower": "right"})
        assert r.status_code == 201, r.text
    pid = live_server.proc.pid
    expected = (
        EVENT_LOOP_NICE if os_allows_nice(EVENT_LOOP_NICE) else os.getpriority(os.PRIO_PROCESS, 0)
    )
    assert os.getpriority(os.PRIO_PROCESS, pid) == expected  # the main thread's tid is the pid
    kids = psutil.Process(pid).children()
    forkserver = [k for k in kids if "forkserver" in " ".join(k.cmdline())]
    assert len(forkserver) == 1, [k.cmdline() for k in kids]
    workers = forkserver[0].children()
    assert workers
    for worker in workers:
        assert os.getpriority(os.PRIO_PROCESS, worker.pid) == FIT_NICE, worker.cmdline()
