"""Replay on a robot that cannot teleport: `replica replay --backend zenoh` against a
`replica robot-sim` process (both real processes, Zenoh on loopback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from server.child_process import ChildProcess
from server.cli import main
from sim import LoopConfig
from tests.sim.test_zenoh_backend import free_endpoint

REPO = Path(__file__).resolve().parents[2]
# As in tests/sim/test_zenoh_process.py: a loaded 2-core machine deschedules processes for
# more than the default 0.1 s now and then; that says nothing about the replay.
ENV = {**os.environ, "REPLICA_ZENOH__STATE_TIMEOUT_S": "1.0"}


def start_robot_sim(*extra: str):
    ep = free_endpoint()
    cmd = [sys.executable, "-m", "server.cli", "robot-sim", "--zenoh-listen", ep, *extra]
    sim = ChildProcess(cmd, "robot-sim: ready", name="robot-sim")
    try:
        sim.wait_ready()
    except BaseException:
        sim.stop()
        raise
    return sim, ep


@pytest.fixture
def robot_sim():
    """A robot-sim with its own watchdog at the default 0.1 s."""
    sim, ep = start_robot_sim()
    try:
        yield ep
    finally:
        sim.stop()


def watcher(ep: str):
    from sim.config import paper_cell
    from sim.zenoh_backend import ZenohBackend
    from sim.zenoh_session import ZenohConfig

    backend = ZenohBackend(
        ("right_arm",), ZenohConfig(connect=(ep,), state_timeout_s=1.0).for_cell(paper_cell())
    )
    assert backend.wait_for_states(20.0)
    return backend


DISPLACE_RPS = np.array([0.5, 0.0, -0.25, 0.0, 0.0, 0.0])


def displace(ep: str, seconds: float = 1.2) -> np.ndarray:
    """Drive robot-sim's right arm away from home (the recording's start): the replay then
    has a real approach to make (~0.6 rad of the shoulder). Returns where it stopped."""
    backend = watcher(ep)
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            backend.send_joint_velocities("right_arm", DISPLACE_RPS)
            time.sleep(0.002)
        backend.send_joint_velocities("right_arm", np.zeros(6))
        time.sleep(0.1)
        return backend.read_state("right_arm").positions.copy()
    finally:
        backend.close()


def replay_cli(episode: Path, ep: str, *extra: str, timeout_s: float = 120.0):
    cmd = [sys.executable, "-m", "server.cli", "replay", str(episode), "--robot", "right_arm"]
    cmd += ["--backend", "zenoh", "--zenoh-connect", ep, *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=ENV)


def test_replay_on_robot_sim_approaches_at_the_joint_bound_then_follows_within_5_mm(
    episode_file, robot_sim
):
    q_away = displace(robot_sim)
    done = replay_cli(episode_file, robot_sim)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    bound = LoopConfig().max_joint_speed_rps
    assert out["backend"] == "zenoh" and out["approach_bound_rps"] == bound
    # The arm was ~0.6 rad away from the recorded start: a real approach move, at the bound
    # (the minimum-jerk profile peaks at it) and never above it (the arm's own reported
    # joint velocities; 3 % for the P correction's share of a tick).
    assert np.abs(q_away).max() > 0.5
    assert out["approach_s"] > 0.8
    assert 0.5 * bound < out["approach_peak_rps"] <= 1.03 * bound, out
    assert out["ticks"] > 1000 and out["duration_s"] > 3.0
    assert out["max_error_mm"] < 5.0, out
    print(f"replay on robot-sim: {out}")


def test_replay_refuses_another_arm_a_pose_out_of_limits_or_no_robot(
    episode_file, tmp_path, capsys
):
    cell = (REPO / "sim/cells/paper.toml").read_text()
    moved = tmp_path / "moved.toml"
    moved.write_text(cell.replace("position = [0.05, 0.90, 0.86]", "position = [0.05, 1.00, 0.86]"))
    small = tmp_path / "small.toml"
    small.write_text(
        "[control]\nworkspace_lo_m = [0.5, -0.1, 0.9]\nworkspace_hi_m = [0.6, 0.1, 1.0]\n"
    )
    nobody = free_endpoint()  # no robot side there
    base = ["replay", str(episode_file), "--robot", "right_arm", "--backend", "zenoh"]
    base += ["--zenoh-connect", nobody]
    assert main([*base, "--cell", str(moved)]) == 2
    assert main([*base, "--config", str(small)]) == 2
    t0 = time.monotonic()
    assert main(base) == 2
    assert time.monotonic() - t0 < 30.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("replica: error: ") for line in err), err
    assert "not the cell's" in err[0] and "T_world_base" in err[0]
    assert "outside the workspace box" in err[1]
    assert "no fresh joint states" in err[2]


def test_ctrl_c_stops_the_arm_itself(episode_file):
    """SIGINT mid-approach: the process sends zero and exits (130). The robot side's watchdog
    is 10 s here, so an arm that is still at once was stopped by the replay's zero."""
    sim, ep = start_robot_sim("--command-timeout-s", "10")
    displace(ep, 2.0)
    watch = watcher(ep)  # before the replay starts, so its approach is seen from the start
    cmd = [sys.executable, "-m", "server.cli", "replay", str(episode_file), "--robot"]
    cmd += ["right_arm", "--backend", "zenoh", "--zenoh-connect", ep]
    # Ctrl-C in a terminal: SIGINT at its default. A suite started in the background by a
    # non-interactive shell (`cmd &`) inherits SIGINT ignored, and so would the replay.
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=ENV,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # the approach has begun
            if np.abs(watch.read_state("right_arm").velocities).max() > 0.2:
                break
            time.sleep(0.01)
        else:
            pytest.fail("the arm never moved")
        assert proc.poll() is None, "the replay ended before the SIGINT"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20.0) == 130, proc.communicate()
        # Still within 2 s (the states in flight arrive first): well before robot-sim's own
        # 10 s watchdog could have stopped it.
        deadline = time.monotonic() + 2.0
        while np.abs(watch.read_state("right_arm").velocities).max() >= 1e-3:
            assert time.monotonic() < deadline, watch.read_state("right_arm").velocities
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
        watch.close()
        sim.stop()
