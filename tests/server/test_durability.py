"""SIGKILL `replica serve` during a stream of writes: every acknowledged write survives."""

import sqlite3
import threading
import time

import httpx
import pytest

from tests.server.conftest import AUTH, LEFT, RIGHT, LiveServer, workspace


def _write_stream(base: str, acked: dict, maps: list, stop: threading.Event, prefix: str) -> None:
    """Upsert keypoints, create workspaces and fit maps until the server dies."""
    i = 0
    with httpx.Client(headers=AUTH, timeout=60) as c:
        while not stop.is_set():
            i += 1
            try:
                if i % 25 == 0:
                    r = c.post(
                        f"{base}/maps",
                        json={"primary": "left", "follower": "right", "method": "rdiff"},
                    )
                    if r.status_code == 201:
                        maps.append(r.json()["id"])
                    continue
                if i % 10 == 0:
                    name = f"{prefix}w{i}"
                    r = c.post(f"{base}/workspaces", json=workspace(name, "arm", {"k": [0, 0, i]}))
                    if r.status_code == 201:
                        acked[(name, "k")] = [0.0, 0.0, float(i)]
                    continue
                name = f"{prefix}k{i}"
                pos = [i * 1e-3, -i * 1e-3, 1.0]
                r = c.put(f"{base}/workspaces/log/keypoints/{name}", json={"position": pos})
                if r.status_code in (200, 201):
                    acked[("log", name)] = pos
            except httpx.TimeoutException:
                continue  # a slow server (a loaded machine): not acknowledged, keep writing
            except httpx.HTTPError:
                return  # the server is gone: this write was never acknowledged


def _kill_during_writes(server: LiveServer, n_acks: int, prefix: str) -> tuple[dict, list]:
    base = f"{server.url}/api/v1"
    acked: dict = {}
    maps: list = []
    stop = threading.Event()
    writer = threading.Thread(target=_write_stream, args=(base, acked, maps, stop, prefix))
    writer.start()
    deadline = time.monotonic() + 600  # bounds a hang only
    while len(acked) < n_acks and time.monotonic() < deadline and writer.is_alive():
        time.sleep(0.01)
    server.kill()  # mid-write: the writer is still sending
    stop.set()
    writer.join(timeout=20)
    assert len(acked) >= n_acks, f"only {len(acked)} writes acknowledged"
    return acked, maps


def _check(server: LiveServer, acked: dict, maps: list) -> None:
    base = f"{server.url}/api/v1"
    with httpx.Client(headers=AUTH, timeout=30) as c:
        by_ws: dict = {}
        for (ws, kp), pos in acked.items():
            by_ws.setdefault(ws, {})[kp] = pos
        for ws, kps in by_ws.items():
            r = c.get(f"{base}/workspaces/{ws}")
            assert r.status_code == 200, (ws, r.text)
            stored = {k["name"]: k["position"] for k in r.json()["keypoints"]}
            for kp, pos in kps.items():
                assert stored.get(kp) == pos, (ws, kp)
        stored_maps = {m["id"] for m in c.get(f"{base}/maps").json()["maps"]}
        assert set(maps) <= stored_maps
        for map_id in maps:
            r = c.post(f"{base}/maps/{map_id}/evaluate", json={"position": LEFT["red"]})
            assert r.status_code == 200


def _integrity(data_dir) -> str:
    conn = sqlite3.connect(data_dir / "replica.sqlite3")
    try:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()


def _setup(server: LiveServer) -> None:
    base = f"{server.url}/api/v1"
    with httpx.Client(headers=AUTH, timeout=30) as c:
        for body in (
            workspace("left", "left_arm", LEFT),
            workspace("right", "right_arm", RIGHT),
            workspace("log", "arm", {}),
        ):
            assert c.post(f"{base}/workspaces", json=body).status_code == 201


def _run(tmp_path, rounds: int, n_acks: int) -> None:
    data = tmp_path / "data"
    server = LiveServer(data, "--no-demo").start()
    _setup(server)
    all_acked: dict = {}
    all_maps: list = []
    try:
        for r in range(rounds):
            acked, maps = _kill_during_writes(server, n_acks, prefix=f"r{r}")
            all_acked.update(acked)
            all_maps.extend(maps)
            assert _integrity(data) == "ok"
            server = LiveServer(data, "--no-demo").start()
            _check(server, all_acked, all_maps)
    finally:
        server.stop()
    assert _integrity(data) == "ok"


def test_sigkill_mid_write_loses_no_acknowledged_write(tmp_path):
    _run(tmp_path, rounds=1, n_acks=40)


@pytest.mark.slow
def test_sigkill_repeatedly_under_heavier_writes(tmp_path):
    _run(tmp_path, rounds=3, n_acks=200)
