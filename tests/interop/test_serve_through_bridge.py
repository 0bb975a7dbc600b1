"""`replica serve --backend zenoh` -> the real zenoh-bridge-ros2dds (namespace /cell1) -> DDS
-> the DDS driver (joint names shuffled): the follower follows as on the twin; either side
going silent stops the other; a bridge restarted mid-run recovers after a reset."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

import numpy as np
import pytest

from sim.cdr import decode_float64_array, decode_joint_state
from sim.zenoh_session import ZenohConfig, open_session
from tests.server.conftest import LEFT, RIGHT
from tests.sim.test_zenoh_process import Teleop, _follower_reaches, _serve, _until

pytestmark = pytest.mark.interop

PREFIX = "cell1"


class Tap:
    """A Zenoh session of its own on the bridge: what replica sends and the bridge returns."""

    def __init__(self, endpoint: str) -> None:
        self._lock = threading.Lock()
        self.commands: list[tuple[float, list[float]]] = []
        self.states: list[tuple[float, float, dict[str, float]]] = []
        # A client: the router forwards to its clients what a peer (replica) publishes; two
        # peers on one router without gossip scouting do not hear each other.
        self.session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))
        self._subs = [
            self.session.declare_subscriber(
                f"{PREFIX}/right_arm/forward_velocity_controller/commands", self._on_command
            ),
            self.session.declare_subscriber(f"{PREFIX}/right_arm/joint_states", self._on_state),
        ]

    def _on_command(self, sample: Any) -> None:
        values = decode_float64_array(sample.payload.to_bytes()).tolist()
        with self._lock:
            self.commands.append((time.monotonic(), values))

    def _on_state(self, sample: Any) -> None:
        msg = decode_joint_state(sample.payload.to_bytes())
        with self._lock:
            velocities = dict(zip(msg.names, msg.velocities.tolist(), strict=True))
            self.states.append((time.monotonic(), msg.stamp_s, velocities))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def _fault_within(t: Teleop, seconds: float, what: str) -> dict:
    t0 = time.monotonic()
    s = _until(lambda: (st := t.state())["fault"] and st, 10, what)
    elapsed = time.monotonic() - t0
    print(f"interop: {what}: {elapsed * 1e3:.0f} ms ({s['fault']})")
    assert elapsed < seconds + 0.05, f"{what}: {elapsed:.3f} s"  # + one HTTP poll
    assert s["engaged"] is False
    return s


def _reset_until_clear(t: Teleop, timeout_s: float) -> None:
    def reset_ok() -> bool:
        t.post("reset")
        time.sleep(0.05)
        return t.state()["fault"] is None

    _until(reset_ok, timeout_s, "reset clears the fault once states flow again")


def _follow(t: Teleop, primary: list[float], follower: list[float]) -> None:
    """`_follower_reaches` at replica's default 100 ms state timeout (the one this suite
    proves): a stall of this shared machine past it is a real, latched fault, so it is reset
    and the follow retried, at most 3 times, and reported."""
    faults: list[str] = []
    while True:
        try:
            _follower_reaches(t, primary, follower)
            break
        except AssertionError as exc:  # a fault on the way (its state is in the message)
            faults.append(str(exc)[:300])
            assert len(faults) <= 3, faults
            _reset_until_clear(t, 30)
    if faults:
        print(f"interop: faults seen (and reset) while following: {faults}")


def test_serve_through_the_bridge(dds_cell, tmp_path):
    cell = dds_cell(f"/{PREFIX}")
    cell.start_bridge()
    driver = cell.start_driver("--joint-order", "shuffled")
    tap = Tap(cell.endpoint)
    serve = None
    t = None
    try:
        _until(lambda: tap.states, 30, "joint states through the bridge")
        serve, url = _serve(
            tmp_path / "data", cell.endpoint, {"REPLICA_ZENOH__NAMESPACE_PREFIX": PREFIX}
        )
        t = Teleop(url)
        _until(lambda: t.state()["loop"] is not None, 30, "loop running")
        if t.state()["fault"]:
            _reset_until_clear(t, 30)
        _until(lambda: t.state()["robots"]["right_arm"]["map_id"] is not None, 120, "demo map")
        _follow(t, LEFT["blue"], RIGHT["blue"])

        # The driver falls silent (frozen, as a hung driver PC would be): replica faults.
        t_silent = time.monotonic()
        os.kill(driver.proc.pid, signal.SIGSTOP)
        s = _fault_within(t, 0.2, "fault after the driver fell silent")
        assert "joint states stale" in s["fault"] and f"'{PREFIX}/" in s["fault"], s["fault"]
        os.kill(driver.proc.pid, signal.SIGCONT)
        _reset_until_clear(t, 30)
        _follow(t, LEFT["red"], RIGHT["red"])

        # The bridge dies and comes back on the same port: a fault, then a reset resumes.
        cell.bridge.kill()
        _fault_within(t, 0.2, "fault after the bridge died")
        cell.start_bridge()
        t_restart = time.monotonic()
        _reset_until_clear(t, 60)
        print(f"interop: reset cleared {time.monotonic() - t_restart:.2f} s after the restart")
        _follow(t, LEFT["blue"], RIGHT["blue"])

        # replica falls silent (frozen while engaged and commanding): the driver stops the arms.
        assert t.state()["engaged"]
        t.close()
        t = None
        t_kill = time.monotonic()
        os.kill(serve.proc.pid, signal.SIGSTOP)
        time.sleep(0.5)
        t_resume = time.monotonic()
        os.kill(serve.proc.pid, signal.SIGCONT)
    finally:
        if t is not None:
            t.close()
        if serve is not None:
            serve.stop()
        tap.close()
    record = cell.stop_driver()

    # The commands replica sent before the driver froze are those the driver decoded: the same
    # values, bit for bit, in the same order, none missing in between.
    sent = [v for ts, v in tap.commands if ts < t_silent - 0.05]
    decoded = [c["data"] for c in record["commands"] if c["robot"] == "right_arm"]
    assert len(sent) > 100
    n = len(sent)
    print(f"interop: {n} commands seen on Zenoh, {len(decoded)} decoded by the driver")
    assert any(decoded[i : i + n] == sent for i in range(len(decoded) - n + 1)), (
        f"{n} commands seen on Zenoh are not a run of the {len(decoded)} the driver decoded"
    )

    # Its watchdog zeroed both arms 0.1 s after replica's last command (at the next tick)...
    for robot in ("left_arm", "right_arm"):
        events = [
            e
            for e in record["watchdog_events"]
            if e["robot"] == robot and t_kill - 0.05 < e["last_command_t"] < t_kill + 0.01
        ]
        assert len(events) == 1, (record["watchdog_events"], t_kill)
        delay = events[0]["stopped_t"] - events[0]["last_command_t"]
        print(f"interop: {robot} zeroed {delay * 1e3:.1f} ms after replica's last command")
        assert 0.1 <= delay <= 0.1 + 0.005, delay
    # ... and the joint states the bridge carried show the arm at rest from 20 ms later.
    stopped = events[0]["stopped_t"]
    after = [v for ts, _, v in tap.states if stopped + 0.02 < ts < t_resume]
    assert after, "no joint states after the watchdog stop"
    top = max(abs(x) for v in after for x in v.values())
    print(f"interop: {len(after)} states from 20 ms after the stop, max |velocity| {top:.1e}")
    assert top < 1e-3
    before = [v for ts, _, v in tap.states if t_kill - 0.3 < ts < t_kill]
    assert before
    assert np.isfinite([x for v in before for x in v.values()]).all()
