"""SIGKILL a real `replica serve` mid-episode: the file reads back, at most 1 s is lost, and
the next start registers the episode as interrupted with a finished file."""

import os
import signal
import threading
import time

import httpx
import psutil
import pytest
from mcap.reader import make_reader

from server.recording import read_mcap
from tests.recording.helpers import R, T, stream_sync, target
from tests.server.conftest import AUTH, LiveServer

pytest.importorskip("mujoco")


def _server(data_dir) -> LiveServer:
    server = LiveServer(data_dir, "--no-demo")
    server.args.remove("--no-loop")  # this test needs the loop and the twin
    return server.start(timeout_s=180)


def _record_then_kill(server: LiveServer, kill_writer: bool) -> tuple[int, float, str]:
    base = server.url
    with httpx.Client(headers=AUTH, timeout=30, base_url=base) as c:
        assert c.put(f"{T}/primary-target", json=target(0.0)).status_code == 200
        assert c.post(f"{T}/engage").json()["engaged"] is True
        rec = c.post(R, json={"name": "killed", "task": "survive kill -9"}).json()
        stop = threading.Event()
        errors: list = []

        def feed() -> None:
            with httpx.Client(headers=AUTH, timeout=5, base_url=base) as f:
                try:
                    while not stop.is_set():
                        stream_sync(f, "", 0.2)
                except (httpx.HTTPError, AssertionError) as exc:
                    errors.append(exc)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        time.sleep(3.0)
        assert c.get(f"{R}/{rec['id']}").json()["frames"] > 100
    proc = psutil.Process(server.proc.pid)
    writers = [p for p in proc.children(recursive=True) if "writer_proc" in " ".join(p.cmdline())]
    # The episode's writer and the spare one waiting for the next episode.
    assert len(writers) == 2, [p.cmdline() for p in proc.children(recursive=True)]
    killed_at = time.time()
    if kill_writer:  # the whole process tree dies at once
        for w in writers:
            os.kill(w.pid, signal.SIGKILL)
    server.kill()
    stop.set()
    feeder.join(10)
    for w in writers:
        w.wait(30)  # alone, a writer finishes its file and exits; the spare just exits
    files = list((server.data_dir / "recordings").glob("*killed.mcap"))
    assert len(files) == 1
    return rec["id"], killed_at, str(files[0])


@pytest.mark.parametrize("kill_writer", [False, True], ids=["server", "server+writer"])
def test_sigkill_mid_episode_loses_at_most_a_second(tmp_path, kill_writer):
    data = tmp_path / "data"
    server = _server(data)
    try:
        rec_id, killed_at, path = _record_then_kill(server, kill_writer)
    finally:
        server.kill()
    raw = read_mcap(path)  # straight after the kill, before any recovery
    assert raw.complete is (not kill_writer)
    loop = raw.messages["/loop"]
    last_s = loop[-1][0] * 1e-9
    print(f"kill_writer={kill_writer}: lost {killed_at - last_s:.3f} s")
    assert killed_at - last_s <= 1.0, f"lost {killed_at - last_s:.3f} s"
    assert len(loop) > 100  # ~3 s of ticks (fewer than 500 Hz on a loaded machine)
    for suffix in ("joint_states", "tcp_pose", "target_pose", "joint_command"):
        # Whole ticks only: every channel holds the same ticks.
        assert abs(raw.count(f"/right_arm/{suffix}") - len(loop)) <= 1

    server = _server(data)
    try:
        with httpx.Client(headers=AUTH, timeout=30, base_url=server.url) as c:
            rec = c.get(f"{R}/{rec_id}").json()
            assert rec["status"] == "stopped" and rec["interrupted"] is True, rec
            assert rec["frames"] == len(loop)
            r = c.get(f"{R}/{rec_id}/mcap")
            assert r.status_code == 200
            got = tmp_path / "got.mcap"
            got.write_bytes(r.content)
            assert c.post(f"{R}/{rec_id}/keep").json()["status"] == "kept"
    finally:
        server.stop()
    # The recovered file is a finished MCAP: the standard indexed reader opens it.
    with open(got, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            summary.channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()
        }
    assert counts["/loop"] == len(loop)


def test_replica_record_cli_against_a_live_server(tmp_path):
    import json
    import subprocess
    import sys

    from tests.server.conftest import REPO, TOKEN

    server = _server(tmp_path / "data")
    try:
        cmd = [sys.executable, "-m", "server.cli", "record", "--url", server.url]
        cmd += ["--token", TOKEN, "--name", "cli-take", "--task", "wave", "--duration", "1.5"]
        out = subprocess.run(
            [*cmd, "--keep"], cwd=REPO, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr
        rec = json.loads(out.stdout.strip().splitlines()[-1])
        assert rec["status"] == "kept" and rec["frames"] > 100 and rec["dropped"] == 0
        bad = subprocess.run(
            [*cmd[:-6], "--token", "wrong-token-0123456789", "--name", "x", "--duration", "1"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert bad.returncode == 2
        assert bad.stderr.strip().startswith("replica: error: server answered 401")
    finally:
        server.stop()
