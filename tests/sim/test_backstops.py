"""The safety backstops that only act when something else already went wrong: each test here
fails when its backstop is deleted (docs/testing.md lists which line each one guards).

Observed on the wire where there is one: a raw Zenoh session stands for the robot side and
records every velocity command it receives, as the UR driver would."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Sequence

import numpy as np
import pytest

from sim import ControlLoop, LoopConfig
from sim.cdr import decode_float64_array, encode_joint_state
from sim.config import DOWN_WXYZ, EXP1_LEFT, HOME_TCP_M
from sim.safety import SpeedLimiter
from sim.zenoh_backend import STAMP_FORMAT, ZenohBackend, read_stamps
from sim.zenoh_session import COMMAND_TOPIC, STATE_TOPIC, UR_JOINT_NAMES, ZenohConfig, open_session
from tests.sim.maps import NonFiniteBeyond
from tests.sim.test_zenoh_backend import free_endpoint, wait_until

DOWN = np.array(DOWN_WXYZ)
HOME = np.array(HOME_TCP_M)
ROBOTS = ("left_arm", "right_arm")


class WireRobot:
    """The robot side of a ZenohBackend on a raw session: publishes joint states (seq in the
    attachment, `positions` fixed) from its own thread while `publishing` is set, and keeps
    every velocity command it receives as (seq, values)."""

    def __init__(self, endpoint: str, positions: dict[str, Sequence[float]]) -> None:
        self.session = open_session(ZenohConfig(connect=(endpoint,)))
        self.positions = {r: np.asarray(q, dtype=float) for r, q in positions.items()}
        self.commands: dict[str, list[tuple[tuple, np.ndarray]]] = {r: [] for r in positions}
        self._lock = threading.Lock()
        self.publishing = threading.Event()
        self.publishing.set()
        self._stop = threading.Event()
        zc = ZenohConfig()
        self._subs = [
            self.session.declare_subscriber(
                zc.key(r, COMMAND_TOPIC), lambda s, r=r: self._on_command(r, s)
            )
            for r in positions
        ]
        self._state_keys = {r: zc.key(r, STATE_TOPIC) for r in positions}
        self._thread = threading.Thread(target=self._publish, daemon=True)
        self._thread.start()

    def _on_command(self, robot: str, sample) -> None:
        stamps = read_stamps(sample)  # (seq, 0) on a command
        with self._lock:
            self.commands[robot].append((stamps, decode_float64_array(sample.payload.to_bytes())))

    def _publish(self) -> None:
        seq = 0
        while not self._stop.wait(0.002):
            if not self.publishing.is_set():
                continue
            seq += 1  # contiguous across pauses: a pause is staleness, never a sequence gap
            for robot, q in self.positions.items():
                payload = encode_joint_state(UR_JOINT_NAMES, q, np.zeros(6), stamp_s=time.time())
                att = struct.pack(STAMP_FORMAT, seq, 0)
                self.session.put(self._state_keys[robot], payload, attachment=att)

    def received(self, robot: str) -> list[tuple[tuple, np.ndarray]]:
        with self._lock:
            return list(self.commands[robot])

    def last(self, robot: str) -> np.ndarray | None:
        got = self.received(robot)
        return got[-1][1] if got else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def _home_positions(cell) -> dict[str, tuple[float, ...]]:
    return {a.name: tuple(a.home_q) for a in cell.arms}


def test_estop_zeroes_every_arm_from_the_callers_thread_while_the_loop_thread_stalls(
    cell, paper_ik_model
):
    """`ControlLoop.estop()` sends the zero itself: with the loop's thread stuck (here in a
    listener that blocks), the robot side still receives zero on every arm, and the loop has
    not ticked in between."""
    ep = free_endpoint()
    # A long state timeout: a stalled test process must not turn this into a backend fault
    # (whose own zero would hide a missing e-stop zero).
    backend = ZenohBackend(ROBOTS, ZenohConfig(listen=(ep,), state_timeout_s=30.0))
    robot = WireRobot(ep, _home_positions(cell))
    loop = None
    release = threading.Event()
    try:
        assert backend.wait_for_states(10.0)
        loop = ControlLoop(
            cell, backend, LoopConfig(watchdog_timeout_s=30.0), ik_model=paper_ik_model
        )
        stall, stalled = threading.Event(), threading.Event()

        def listener(_snapshot) -> None:
            if stall.is_set():
                stalled.set()
                release.wait(60.0)

        loop.add_listener(listener)
        # Far from where the arms stand (they never move here): every tick commands motion.
        loop.set_primary_target(np.array(EXP1_LEFT["red"]), DOWN)
        loop.engage()
        loop.start()
        wait_until(
            lambda: all(
                (v := robot.last(r)) is not None and np.abs(v).max() > 1e-3 for r in ROBOTS
            ),
            20.0,
        )
        stall.set()
        assert stalled.wait(20.0)
        seq = loop.snapshot().seq
        loop.estop()
        # Commands arrive in order: once the last one is zero, the e-stop's zero has landed.
        wait_until(lambda: all(np.array_equal(robot.last(r), np.zeros(6)) for r in ROBOTS), 10.0)
        assert stalled.is_set() and not release.is_set()
        assert loop.snapshot().seq == seq, "the loop ticked: the zero may not be the e-stop's"
        release.set()
        wait_until(lambda: loop.snapshot().estop, 10.0)  # and the loop's ticks latch it
        assert np.array_equal(robot.last("left_arm"), np.zeros(6))
    finally:
        release.set()
        if loop is not None:
            loop.stop()
        robot.close()
        backend.close()


def test_one_zero_command_goes_out_on_the_wire_when_a_fault_begins(cell):
    ep = free_endpoint()
    # 0.5 s: long enough that a loaded machine does not fault the link by itself mid-test.
    backend = ZenohBackend(("right_arm",), ZenohConfig(listen=(ep,), state_timeout_s=0.5))
    robot = WireRobot(ep, {"right_arm": cell.arm("right_arm").home_q})
    try:
        assert backend.wait_for_states(10.0)
        moving = np.full(6, 0.2)
        backend.send_joint_velocities("right_arm", moving)
        wait_until(lambda: robot.received("right_arm"), 10.0)

        robot.publishing.clear()  # the robot side goes quiet
        wait_until(lambda: backend.fault("right_arm") is not None, 10.0)
        assert "stale" in backend.fault("right_arm")
        suppressed = backend.health().robots[0].commands_suppressed
        for _ in range(5):  # the loop keeps commanding; nothing more may go out
            backend.send_joint_velocities("right_arm", moving)
            backend.fault("right_arm")
        assert backend.health().robots[0].commands_suppressed == suppressed + 5

        robot.publishing.set()
        wait_until(lambda: backend.fault("right_arm") is None, 10.0)
        marker = np.full(6, 0.125)
        backend.send_joint_velocities("right_arm", marker)
        # In order on one publisher: once the marker is in, everything sent before it is too.
        wait_until(lambda: np.array_equal(robot.last("right_arm"), marker), 10.0)
        values = [v for _, v in robot.received("right_arm")]
        seqs = [s for s, _ in robot.received("right_arm")]
        zeros = [i for i, v in enumerate(values) if not v.any()]
        assert len(zeros) == 1, [v.tolist() for v in values]
        assert zeros[0] == len(values) - 2  # the fault's zero, then the marker
        assert all(np.array_equal(v, moving) for v in values[: zeros[0]])
        assert seqs[zeros[0]] == (0, 0)  # not a loop command: no command seq
    finally:
        robot.close()
        backend.close()


def test_bridge_path_header_stamp_gap_and_backwards_stamp_are_faults():
    """Through the ROS bridge there are no attachments: gaps show in the header stamps only."""
    ep = free_endpoint()
    timeout_s = 1.0  # long: the fault after a gap lasts this long, and the test must see it
    backend = ZenohBackend(("right_arm",), ZenohConfig(listen=(ep,), state_timeout_s=timeout_s))
    raw = open_session(ZenohConfig(connect=(ep,)))
    key = ZenohConfig().key("right_arm", STATE_TOPIC)
    stamp = [1_000.0]

    def put(step_s: float) -> None:
        stamp[0] += step_s
        raw.put(key, encode_joint_state(UR_JOINT_NAMES, np.zeros(6), stamp_s=stamp[0]))

    def steady_until_clear() -> None:
        # Header stamps 2 ms apart, whatever the wall clock does: only the stamps are judged.
        wait_until(lambda: (put(0.002), backend.fault("right_arm"))[1] is None, 20.0)

    try:
        steady_until_clear()
        received = backend.health().robots[0].states_received
        put(0.0)  # a repeated stamp is no gap
        put(0.5 * timeout_s)  # nor is a jump within the timeout
        wait_until(lambda: backend.health().robots[0].states_received >= received + 2)
        assert backend.fault("right_arm") is None

        put(3.0 * timeout_s)
        wait_until(lambda: backend.fault("right_arm") is not None, 5.0)
        assert "state gap of 3000 ms in header stamps" in backend.fault("right_arm")
        steady_until_clear()

        put(-0.010)
        wait_until(lambda: backend.fault("right_arm") is not None, 5.0)
        assert "header stamp went back by 10.0 ms" in backend.fault("right_arm")
        assert backend.health().robots[0].states_lost == 0  # no seq: nothing to count
        steady_until_clear()
    finally:
        raw.close()
        backend.close()


def test_limiter_joint_speed_binds_alone_and_names_the_arm():
    limiter = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=0.5, release_s=0.2)
    scale, why = limiter.update({"a": 0.1, "b": 0.2}, {"a": 2.0, "b": 1.0}, 0.002)
    assert scale == pytest.approx(0.25) and why.startswith("a joint speed 2.000 rad/s > 0.5")
    # Limits allow it again: back to 1 linearly over release_s, saying why it is still below.
    scale, why = limiter.update({"a": 0.0}, {"a": 0.0}, 0.02)
    assert scale == pytest.approx(0.35) and why == "releasing after a limit"
    # The tighter of the two limits wins when both bind.
    scale, why = limiter.update({"a": 4.0}, {"a": 1.0}, 0.002)
    assert scale == pytest.approx(0.25) and why.startswith("a tcp speed")


def test_joint_speed_limit_binds_in_the_loop_while_the_tcp_limit_does_not(make_loop):
    limit = 0.3
    loop, backend = make_loop(max_speed_mps=10.0, max_joint_speed_rps=limit)
    loop.set_primary_target(HOME, DOWN)
    loop.engage()
    far = np.array(EXP1_LEFT["red"])
    snaps, joint = [], []
    for _ in range(500):  # 1 s towards a keypoint 0.4 m away
        loop.set_primary_target(far, DOWN)
        snaps.append(loop.run_ticks(1))
        joint.append(np.abs(backend.read_state("left_arm").velocities).max())
    limited = [s.limited_by for s in snaps if s.limited_by is not None]
    assert len(limited) > 250
    assert all("joint speed" in w or w == "releasing after a limit" for w in limited), limited
    assert any(w.startswith("left_arm joint speed") for w in limited)
    assert max(s.robots["left_arm"].commanded_mps for s in snaps) < 1.0  # far below 10 m/s
    # The QP alone would allow 2x the limit (hard_joint_speed_factor): the limiter holds it.
    assert limit * 0.8 < max(joint) <= limit * 1.05


def test_workspace_clamp_holds_every_face_of_the_box_and_the_reach():
    """A mapped target outside the box lands on the face it crossed (each of the six), one
    beyond reach on the reach sphere (flange), and the result is always allowed."""
    from sim.safety import Workspace

    lo, hi = np.array([0.2, -0.2, 0.85]), np.array([1.0, 0.8, 1.45])
    far = Workspace(lo=lo, hi=hi, shoulder=np.array([0.6, 0.3, 1.15]), reach_m=5.0)
    centre = (lo + hi) / 2
    for axis in range(3):
        for bound, sign in ((lo, -1.0), (hi, 1.0)):
            p = centre.copy()
            p[axis] = bound[axis] + sign * 0.3
            out = far.clamp(p, DOWN)
            want = centre.copy()
            want[axis] = bound[axis]
            np.testing.assert_allclose(out, want, atol=1e-12, err_msg=f"axis {axis}")
            assert far.violation(out, DOWN) is None
    near = Workspace(lo=lo, hi=hi, shoulder=np.array([0.6, 0.3, 1.15]), reach_m=0.3)
    p = np.array([0.95, 0.75, 1.0])  # in the box, beyond reach
    assert "out of reach" in near.violation(p, DOWN)
    out = near.clamp(p, DOWN)
    assert near.violation(out, DOWN) is None
    flange = near.flange(out, DOWN)
    assert np.linalg.norm(flange - near.shoulder) == pytest.approx(0.3, abs=1e-6)


def test_a_broken_session_never_raises_into_the_control_loop(cell):
    """Publishing on a session that died (here: closed under the backend) is recorded, not
    raised: neither a command nor the zero a fault sends may throw into the loop's thread."""
    ep = free_endpoint()
    backend = ZenohBackend(("right_arm",), ZenohConfig(listen=(ep,), state_timeout_s=1.0))
    robot = WireRobot(ep, {"right_arm": cell.arm("right_arm").home_q})
    try:
        assert backend.wait_for_states(10.0)
        robot.close()  # no more states from here on
        backend.session.close()
        backend.send_joint_velocities("right_arm", np.zeros(6))  # fresh state: it publishes
        assert "publish on 'right_arm/forward_velocity_controller/commands' failed" in (
            backend.health().robots[0].last_error
        )
        # The state goes stale: the fault's zero command fails to publish too, silently.
        wait_until(lambda: backend.fault("right_arm") is not None, 10.0)
        assert "stale" in backend.fault("right_arm")
    finally:
        backend.close()


def test_a_control_fault_zeroes_every_arm_in_the_tick_it_happens(cell, paper_ik_model):
    """A follower's map fails mid-run: in that very tick every arm gets zero (seen on the wire,
    before any further tick), and the loop then holds them stopped and disengaged."""
    ep = free_endpoint()
    backend = ZenohBackend(ROBOTS, ZenohConfig(listen=(ep,), state_timeout_s=30.0))
    robot = WireRobot(ep, _home_positions(cell))
    try:
        assert backend.wait_for_states(10.0)
        loop = ControlLoop(
            cell, backend, LoopConfig(watchdog_timeout_s=30.0), ik_model=paper_ik_model
        )
        loop.set_follower_map("right_arm", NonFiniteBeyond(0.35), force=True)
        start = np.array(EXP1_LEFT["blue"])  # y = 0.16
        loop.set_primary_target(start, DOWN)
        loop.engage()
        for _ in range(20):
            loop.set_primary_target(start, DOWN)
            loop.run_ticks(1)
        wait_until(lambda: all(np.abs(robot.last(r)).max() > 1e-3 for r in ROBOTS), 10.0)
        loop.set_primary_target(np.array(EXP1_LEFT["red"]), DOWN)  # y = 0.48: the map fails
        s = loop.run_ticks(1)
        assert s.fault.startswith("control: TargetError") and s.engaged is False
        wait_until(lambda: all(not robot.last(r).any() for r in ROBOTS), 10.0)
        for _ in range(50):  # the loop keeps ticking, stopped, without a second fault
            s = loop.run_ticks(1)
        assert s.fault.startswith("control: TargetError") and s.engaged is False
        assert all(not robot.last(r).any() for r in ROBOTS)
    finally:
        robot.close()
        backend.close()


def test_disengage_and_reset_leave_plain_booleans_and_no_arm_fault(make_loop):
    loop, _ = make_loop()
    s = loop.run_ticks(1)
    loop.reset()  # before any target: nothing to clear, and nothing made up
    s = loop.run_ticks(1)
    assert s.estop is False and s.engaged is False and s.fault is None
    assert all(r.fault is None for r in s.robots.values())
    loop.set_primary_target(HOME, DOWN)
    loop.engage()
    assert loop.run_ticks(1).engaged is True
    loop.disengage()
    s = loop.run_ticks(1)
    assert s.engaged is False and s.fault is None
    loop.estop()
    loop.reset()
    s = loop.run_ticks(1)
    assert s.estop is False and s.engaged is False and s.fault is None
