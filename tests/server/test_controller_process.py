"""The controller as its own process, with real processes and real Zenoh sessions on loopback:
e-stop across controllers, SIGKILL of either side, restarts, children dying with serve, the
WebSocket input, and a controller on another endpoint (`--controller-connect`)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time

import httpx
import numpy as np
import pytest

from server.child_process import ChildProcess
from tests.server.conftest import AUTH, TOKEN, LiveServer, api, make_settings

pytest.importorskip("mujoco")
pytest.importorskip("zenoh")

T = "/api/v1/teleop"
HOME = [0.6, 0.3, 1.15]
DOWN = [0.0, 1.0, 0.0, 0.0]


def free_port() -> int:
    from server.runtime import free_port as pick

    return pick()


class StateWatch:
    """A bare Zenoh subscriber to the controllers' decimated state: it sends no heartbeat, so
    it is no server."""

    def __init__(self, endpoint: str, cell: str = "paper") -> None:
        import zenoh

        from sim.zenoh_session import ZenohConfig, open_session

        self.states: list[tuple[float, dict]] = []
        self.session = open_session(ZenohConfig(connect=(endpoint,)))
        self.sub = self.session.declare_subscriber(
            f"replica/{cell}/controller/*/state/slow",
            lambda s: self.states.append((time.monotonic(), json.loads(s.payload.to_bytes()))),
        )
        self._zenoh = zenoh

    def wait(self, pred, timeout_s: float, after: float = 0.0) -> tuple[float, dict]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for t, s in list(self.states):
                if t >= after and pred(s):
                    return t, s
            time.sleep(0.002)
        last = self.states[-1][1] if self.states else None
        raise AssertionError(f"no matching state within {timeout_s} s; last: {last}")

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def start_controller(endpoint: str, cid: str = "far") -> ChildProcess:
    args = [sys.executable, "-m", "server.cli", "controller", "--listen", endpoint, "--id", cid]
    return ChildProcess(args, "controller: ready", name="controller").wait_ready(120)


def serve(data_dir, *extra: str, env: dict[str, str] | None = None) -> LiveServer:
    server = LiveServer(data_dir, "--no-demo", *extra, env=env)
    server.args.remove("--no-loop")
    return server.start(timeout_s=180)


def stream_targets(url: str, seconds: float) -> None:
    with httpx.Client(base_url=url, headers=AUTH) as c:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            r = c.put(f"{T}/primary-target", json={"position": HOME, "wxyz": DOWN})
            assert r.status_code == 200, r.text
            time.sleep(0.01)


def test_remote_controller_stops_when_the_server_is_killed_and_resumes_after_reset(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ctl = start_controller(endpoint)
    watch = StateWatch(endpoint)
    srv = serve(tmp_path / "data", "--controller-connect", endpoint)
    try:
        with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as c:
            s = c.get(f"{T}/state").json()
            assert s["fault"] is None and set(s["robots"]) == {"left_arm", "right_arm"}
            c.put(f"{T}/primary-target", json={"position": HOME, "wxyz": DOWN})
            s = c.post(f"{T}/engage").json()
            assert s.get("engaged") is True, s
        stream_targets(srv.url, 0.3)
        watch.wait(lambda s: s["engaged"], 2.0)
        t_kill = time.monotonic()
        srv.kill()
        t_stop, s = watch.wait(lambda s: s["fault_code"] == "SERVER_SILENT", 2.0, after=t_kill)
        # 0.2 s of silence, plus up to one heartbeat period and one decimated state (20 ms)
        assert t_stop - t_kill < 0.2 + 0.05 + 0.05, t_stop - t_kill
        assert not s["engaged"]
        assert all(r["commanded_mps"] == 0.0 for r in s["robots"].values())
        # A new server finds the controller stopped, with the reason, until a reset.
        srv = serve(tmp_path / "data", "--controller-connect", endpoint)
        with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as c:
            s = c.get(f"{T}/state").json()
            assert s["engaged"] is False and s["fault"].startswith("server silent"), s
            assert c.post(f"{T}/engage").status_code == 409
            s = c.post(f"{T}/reset").json()
            assert s["fault"] is None and s["engaged"] is False
            c.put(f"{T}/primary-target", json={"position": HOME, "wxyz": DOWN})
            assert c.post(f"{T}/engage").json()["engaged"] is True
            c.post(f"{T}/disengage")
    finally:
        srv.stop()
        watch.close()
        assert ctl.stop(15) == 0  # SIGTERM: a clean exit


@pytest.mark.anyio
async def test_estop_reaches_both_controllers_and_a_killed_one_is_a_fault(tmp_path):
    settings = make_settings(tmp_path, loop=True, controller={"split": ["left_arm", "right_arm"]})
    async with api(settings) as c:
        rt = c.app.state.services.runtime
        assert len(rt.children) == 2, rt.problems
        s = (await c.get(f"{T}/state")).json()
        assert s["fault"] is None, s
        await c.put(f"{T}/primary-target", json={"position": HOME, "wxyz": DOWN})
        assert (await c.post(f"{T}/engage")).json()["engaged"] is True
        times = []
        for _ in range(5):
            t = time.perf_counter()
            s = (await c.post(f"{T}/estop")).json()
            times.append(time.perf_counter() - t)
            # the answer is both controllers' state after the e-stop took effect
            assert s["estop"] is True and s["engaged"] is False
            states = rt.loop.states()
            assert set(states) == {"c0", "c1"} and all(x["estop"] for x in states.values())
            assert (await c.post(f"{T}/reset")).json()["estop"] is False
        # Kill one controller: a fault in the API within 0.2 s.
        child = rt.children[1]
        pid = child.proc.pid
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        while True:
            s = (await c.get(f"{T}/state")).json()
            if s["fault"] is not None:
                break
            assert time.monotonic() - t_kill < 1.0
            await asyncio.sleep(0.005)
        assert time.monotonic() - t_kill <= 0.2, time.monotonic() - t_kill
        assert s["fault"].startswith("controller lost") and s["engaged"] is False
        # It is restarted; the fault stays latched until a reset, then all is clean.
        deadline = time.monotonic() + 120
        while child.proc.pid == pid or "right_arm" not in rt.loop.snapshot().robots:
            assert time.monotonic() < deadline, "the controller was not restarted"
            await asyncio.sleep(0.1)
        assert (await c.post(f"{T}/engage")).status_code == 409
        s = (await c.post(f"{T}/reset")).json()
        assert s["fault"] is None and s["engaged"] is False and s["estop"] is False
        await c.put(f"{T}/primary-target", json={"position": HOME, "wxyz": DOWN})
        assert (await c.post(f"{T}/engage")).json()["engaged"] is True
    assert max(times) < 1.0  # generous here; `replica bench load` measures the p99


def test_websocket_input_and_children_die_with_a_killed_serve(tmp_path):
    import psutil
    import websockets

    # Judged here: the stream's input and the children's end. Not the timeouts (their own
    # tests judge them): this test process paces targets at an ordinary priority beside a fit
    # worker, and on a loaded machine it may really go quiet for 0.2 s, which the watchdog and
    # the heartbeat rightly stop.
    quiet_ok = {"REPLICA_CONTROL__WATCHDOG_TIMEOUT_S": "2.0"}
    quiet_ok["REPLICA_CONTROLLER__SERVER_TIMEOUT_S"] = "2.0"
    srv = serve(tmp_path / "data", env=quiet_ok)
    try:
        with httpx.Client(base_url=srv.url, headers=AUTH, timeout=60) as c:
            from tests.server.conftest import LEFT, RIGHT, workspace

            c.post("/api/v1/workspaces", json=workspace("left", "left_arm", LEFT))
            c.post("/api/v1/workspaces", json=workspace("right", "right_arm", RIGHT))
            r = c.post("/api/v1/maps", json={"primary": "left", "follower": "right"})
            assert r.status_code == 201, r.text  # the fit pool now runs

        async def drive() -> dict:
            url = srv.url.replace("http://", "ws://") + f"/api/v1/stream?token={TOKEN}"
            async with websockets.connect(url) as ws:
                goal = [0.62, 0.3, 1.15]
                await ws.send(json.dumps({"type": "target", "position": goal, "wxyz": DOWN}))
                await ws.send(json.dumps({"type": "clutch", "engaged": True}))
                await ws.send(json.dumps({"type": "target", "position": [9, 0, 1], "seq": 1}))
                error = None
                last = None
                end = time.monotonic() + 5.0
                seq = 10
                while time.monotonic() < end:
                    seq += 1
                    msg = {
                        "type": "target",
                        "position": goal,
                        "wxyz": DOWN,
                        "seq": seq,
                        "stamp_s": time.time(),
                    }
                    await ws.send(json.dumps(msg))
                    reply = json.loads(await ws.recv())
                    if reply["type"] == "error":
                        error = reply
                    else:
                        last = reply
                await ws.send(json.dumps({"type": "clutch", "engaged": False}))
                await ws.send(json.dumps({"type": "gripper", "robot": "left_arm", "closure": 2}))
                while True:
                    reply = json.loads(await ws.recv())
                    if reply["type"] == "error" and reply["for"] == "gripper":
                        break
                return {"error": error, "last": last, "gripper": reply}

        out = asyncio.run(drive())
        assert out["error"] is not None, out
        assert out["error"]["field"] == "position" and out["error"]["seq"] == 1, out
        assert out["gripper"]["field"] == "closure", out
        last = out["last"]
        assert last["engaged"] is True and last["fault"] is None, last
        actual = last["robots"]["left_arm"]["actual"]["position"]
        assert np.linalg.norm(np.subtract(actual, [0.62, 0.3, 1.15])) < 0.01, last

        kids = psutil.Process(srv.proc.pid).children(recursive=True)
        names = " ".join(" ".join(k.cmdline()) for k in kids)
        assert "controller" in names and "forkserver" in names, names
        srv.kill()
        _gone, alive = psutil.wait_procs(kids, timeout=10)
        assert not alive, [" ".join(p.cmdline()) for p in alive]
    finally:
        srv.stop()
