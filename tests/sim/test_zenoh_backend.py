"""ZenohBackend against a real robot side on loopback Zenoh (RobotSim in this process, or a
raw Zenoh session publishing hand-made joint states)."""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from sim import MujocoBackend
from sim.cdr import encode_float64_array, encode_joint_state
from sim.errors import BackendError
from sim.robot_sim import RobotSim, RobotSimConfig, query_stats
from sim.zenoh_backend import STAMP_FORMAT, ZenohBackend
from sim.zenoh_session import UR_JOINT_NAMES, ZenohConfig, open_session

ROBOTS = ("left_arm", "right_arm")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_until(cond: Callable[[], object], timeout_s: float = 5.0) -> float:
    """Seconds until cond() is truthy; fails the test after timeout_s."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(0.002)
    return time.monotonic() - t0


@pytest.fixture
def cell_model(cell, paper_model):
    return cell, paper_model


def make_sim(cell_model, zc: ZenohConfig, **kw) -> RobotSim:
    cell, model = cell_model
    sim = RobotSim(MujocoBackend(cell, model=model), RobotSimConfig(ROBOTS, zc, **kw))
    sim.start()
    return sim


# The backend's state timeout in the RobotSim tests: the default 0.1 s is shorter than the
# stalls of a loaded 2-core machine (seen: "joint states stale (157 ms > 100 ms)"), which
# would fault tests that are about something else.
LINK_TIMEOUT_S = 2.0


@pytest.fixture
def link(cell_model) -> Iterator[tuple[RobotSim, ZenohBackend, str]]:
    ep = free_endpoint()
    sim = make_sim(cell_model, ZenohConfig(listen=(ep,)))
    backend = ZenohBackend(ROBOTS, ZenohConfig(connect=(ep,), state_timeout_s=LINK_TIMEOUT_S))
    try:
        assert backend.wait_for_states(10.0)
        yield sim, backend, ep
    finally:
        backend.close()
        sim.stop()


def drive(backend: ZenohBackend, robot: str, v: np.ndarray, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        backend.send_joint_velocities(robot, v)
        time.sleep(0.002)


def test_commands_move_the_named_arm_and_states_come_back(link):
    _, backend, _ = link
    q0 = {r: backend.read_state(r).positions.copy() for r in ROBOTS}
    v = np.array([0.3, 0, 0, 0, 0, 0])
    # Until the first joint has turned 0.05 rad (however long a loaded machine takes).
    wait_until(
        lambda: (
            backend.send_joint_velocities("right_arm", v),
            backend.read_state("right_arm").positions[0] - q0["right_arm"][0] > 0.05,
        )[1],
        30.0,
    )
    st = backend.read_state("right_arm")
    assert st.names == UR_JOINT_NAMES
    moved = st.positions - q0["right_arm"]
    assert 0.05 < moved[0] < 0.1  # the joint commanded, and only it
    assert np.all(np.abs(moved[1:]) < 0.02)
    np.testing.assert_allclose(backend.read_state("left_arm").positions, q0["left_arm"], atol=0.01)
    assert np.isfinite(st.gripper)
    h = backend.health()
    assert h.ok and {r.robot for r in h.robots} == set(ROBOTS)
    trips = backend.take_round_trips_s("right_arm")
    assert trips.size > 0 and np.all(trips > 0)  # measured (how many depends on the load)
    assert backend.take_round_trips_s("right_arm").size < trips.size  # taken: forgotten


def test_robot_side_watchdog_stops_an_arm_without_commands(link):
    sim, backend, _ = link
    drive(backend, "right_arm", np.array([0.3, 0, 0, 0, 0, 0]), 0.3)
    assert abs(backend.read_state("right_arm").velocities[0]) > 0.2
    # No more commands: past command_timeout_s (0.1 s) the robot side stops the arm itself.
    wait_until(lambda: abs(backend.read_state("right_arm").velocities[0]) < 0.01, 10.0)
    stats = {s.robot: s for s in sim.stats()}
    # At least once: a test thread stalled > 0.1 s while driving (a loaded machine) is a
    # watchdog stop too.
    assert stats["right_arm"].watchdog_stops >= 1
    assert stats["right_arm"].watchdog_active
    assert stats["left_arm"].watchdog_stops == 0  # never commanded: nothing to stop


def test_command_lengths_are_checked_before_sending(link):
    _, backend, _ = link
    sent = backend.health().robots[1].commands_sent
    for bad in (np.zeros(5), np.zeros(7), np.zeros((2, 6)), np.array([0, 0, np.nan, 0, 0, 0])):
        with pytest.raises(BackendError, match="right_arm"):
            backend.send_joint_velocities("right_arm", bad)
    with pytest.raises(BackendError, match="unknown robot"):
        backend.send_joint_velocities("third_arm", np.zeros(6))
    with pytest.raises(BackendError, match=r"\[0, 1\]"):
        backend.send_gripper("right_arm", 1.5)
    assert backend.health().robots[1].commands_sent == sent


def test_robot_sim_drops_wrong_length_commands_like_the_ur_driver(link):
    sim, _, ep = link
    raw = open_session(ZenohConfig(connect=(ep,)))
    try:
        key = "right_arm/forward_velocity_controller/commands"
        wait_until(
            lambda: (
                (raw.put(key, encode_float64_array(np.zeros(5))), sim.stats())[1][
                    1
                ].commands_rejected
                > 0
            )
        )
        raw.put(key, b"\x00\x01\x00\x00garbage")
        wait_until(lambda: sim.stats()[1].commands_rejected >= 2)
        stats = query_stats(raw, sim.stats_key)
        assert stats["robots"]["right_arm"]["commands_rejected"] >= 2
        assert stats["robots"]["right_arm"]["commands_received"] == 0
    finally:
        raw.close()


def test_gripper_command_reaches_the_twin(link):
    _, backend, _ = link
    end = time.monotonic() + 3.0
    while backend.read_state("left_arm").gripper < 0.5 and time.monotonic() < end:
        backend.send_gripper("left_arm", 1.0)
        time.sleep(0.02)
    assert backend.read_state("left_arm").gripper > 0.5


def test_stale_states_fault_past_the_timeout_then_recover_with_a_new_robot_side(link, cell_model):
    sim, backend, ep = link
    drive(backend, "right_arm", np.zeros(6), 0.05)
    sim.stop()
    wait_until(lambda: backend.fault("right_arm") is not None, 10.0)
    # Stale once older than state_timeout_s, judged on the backend's own clock.
    fault = backend.fault("right_arm")
    assert fault.startswith("right_arm: joint states stale (") and "> 2000 ms" in fault
    # The age it reports is the states' age in ms: past the timeout, not absurd.
    age_ms = float(fault.split("stale (", 1)[1].split(" ms", 1)[0])
    assert 2000 <= age_ms < 60_000, fault
    with pytest.raises(BackendError, match="right_arm: joint states stale"):
        backend.read_state("right_arm")
    before = backend.health().robots[1]
    backend.send_joint_velocities("right_arm", np.ones(6) * 0.1)
    after = backend.health().robots[1]
    assert after.commands_suppressed == before.commands_suppressed + 1
    assert after.commands_sent == before.commands_sent
    assert not backend.health().ok

    sim2 = make_sim(cell_model, ZenohConfig(listen=(ep,)))
    try:
        wait_until(lambda: backend.fault("right_arm") is None, 10.0)
        assert backend.read_state("right_arm").positions.shape == (6,)
    finally:
        sim2.stop()


def test_through_a_router_with_both_sides_in_client_mode(cell_model):
    ep = free_endpoint()
    router = open_session(ZenohConfig(mode="router", listen=(ep,)))
    sim = backend = None
    try:
        sim = make_sim(cell_model, ZenohConfig(mode="client", connect=(ep,)))
        backend = ZenohBackend(ROBOTS, ZenohConfig(mode="client", connect=(ep,)))
        assert backend.wait_for_states(10.0)
        q0 = backend.read_state("left_arm").positions[0]
        drive(backend, "left_arm", np.array([-0.3, 0, 0, 0, 0, 0]), 0.4)
        assert backend.read_state("left_arm").positions[0] < q0 - 0.05
    finally:
        if backend is not None:
            backend.close()
        if sim is not None:
            sim.stop()
        router.close()


# --- hand-made joint states from a raw Zenoh session ------------------------------------------


RAW_TIMEOUT_S = 1.0


@pytest.fixture
def raw_link() -> Iterator[tuple[ZenohBackend, object]]:
    ep = free_endpoint()
    # A 1 s state timeout: a fault after a gap lasts that long, long enough for a test on a
    # loaded machine to look at it before staleness (no states while it looks) replaces it.
    backend = ZenohBackend(("right_arm",), ZenohConfig(listen=(ep,), state_timeout_s=RAW_TIMEOUT_S))
    raw = open_session(ZenohConfig(connect=(ep,)))
    try:
        yield backend, raw
    finally:
        raw.close()
        backend.close()


def put_state(raw, names, q, seq: int | None = None) -> None:
    att = None if seq is None else struct.pack(STAMP_FORMAT, seq, 0)
    payload = encode_joint_state(names, q, np.zeros(len(q)), stamp_s=time.time())
    raw.put("right_arm/joint_states", payload, attachment=att)


def test_joints_are_matched_by_name_not_position(raw_link):
    backend, raw = raw_link
    names = ("wrist_3_joint", "elbow_joint", "extra_joint", *UR_JOINT_NAMES[:2], "gripper")
    names = (*names, *UR_JOINT_NAMES[3:5])
    value = {n: float(i) for i, n in enumerate(names)}
    q = [value[n] for n in names]
    wait_until(lambda: (put_state(raw, names, q), backend.health().robots[0].states_received)[1])
    st = backend.read_state("right_arm")
    np.testing.assert_array_equal(st.positions, [value[n] for n in UR_JOINT_NAMES])
    assert st.gripper == value["gripper"]


def test_malformed_states_are_counted_and_ignored(raw_link):
    backend, raw = raw_link
    good = np.arange(6, dtype=float)
    wait_until(
        lambda: (put_state(raw, UR_JOINT_NAMES, good), backend.fault("right_arm"))[1] is None
    )
    bad_payloads = [
        b"",
        b"\x00\x01\x00\x00",
        encode_joint_state(UR_JOINT_NAMES, good)[:30],
        b"\x00\x01\x00\x00" + bytes(range(200)),
        encode_joint_state(UR_JOINT_NAMES[:5], good[:5]),  # a joint is missing
        encode_joint_state(UR_JOINT_NAMES, [0, 0, np.nan, 0, 0, 0]),
    ]
    for payload in bad_payloads:
        raw.put("right_arm/joint_states", payload)
    wait_until(lambda: backend.health().robots[0].states_malformed == len(bad_payloads))
    put_state(raw, UR_JOINT_NAMES, good)
    np.testing.assert_array_equal(backend.read_state("right_arm").positions, good)
    assert backend.fault("right_arm") is None
    assert "ignored a state" in backend.health().robots[0].last_error


def test_a_sequence_gap_is_a_fault_until_states_flow_again(raw_link):
    backend, raw = raw_link
    q = np.zeros(6)
    seq = 1
    while backend.health().robots[0].states_received == 0:
        put_state(raw, UR_JOINT_NAMES, q, seq)
        seq += 1
        time.sleep(0.002)
        assert seq < 3000
    for _ in range(5):
        put_state(raw, UR_JOINT_NAMES, q, seq)
        seq += 1
    seq += 3  # three states lost
    t_gap = time.monotonic()
    put_state(raw, UR_JOINT_NAMES, q, seq)
    wait_until(lambda: backend.fault("right_arm") is not None, 10.0)
    assert "sequence gap: 3 joint states lost" in backend.fault("right_arm")
    with pytest.raises(BackendError, match="sequence gap"):
        backend.read_state("right_arm")
    assert backend.health().robots[0].states_lost == 3
    assert backend.health().robots[0].last_error == backend.fault("right_arm")

    def flow_again(since: float) -> None:
        nonlocal seq
        while backend.fault("right_arm") is not None:
            seq += 1
            put_state(raw, UR_JOINT_NAMES, q, seq)
            time.sleep(0.002)
            assert time.monotonic() - since < 30.0

    flow_again(t_gap)
    # Held for state_timeout_s after the gap arrived, which is after it was sent.
    assert time.monotonic() - t_gap >= RAW_TIMEOUT_S
    backend.read_state("right_arm")
    # One state lost is a gap too, and the losses add up.
    seq += 2
    put_state(raw, UR_JOINT_NAMES, q, seq)
    wait_until(lambda: backend.fault("right_arm") is not None, 10.0)
    assert "sequence gap: 1 joint states lost" in backend.fault("right_arm")
    assert backend.health().robots[0].states_lost == 4
    flow_again(time.monotonic())
    # The same seq again is no gap: the sender restarted (or repeats itself).
    put_state(raw, UR_JOINT_NAMES, q, seq)
    wait_until(lambda: backend.fault("right_arm") is not None, 10.0)
    assert f"sequence restarted ({seq} -> {seq})" in backend.fault("right_arm")
    assert backend.health().robots[0].states_lost == 4


def test_no_state_yet_is_a_fault_naming_the_key(raw_link):
    backend, _ = raw_link
    assert "no joint state received yet on 'right_arm/joint_states'" in backend.fault("right_arm")
    with pytest.raises(BackendError, match="no joint state"):
        backend.read_state("right_arm")
    assert not backend.wait_for_states(0.05)


def test_close_is_idempotent_and_final(raw_link):
    backend, _ = raw_link
    backend.close()
    backend.close()
    with pytest.raises(BackendError, match="closed"):
        backend.send_joint_velocities("right_arm", np.zeros(6))


def _echoed(backend: ZenohBackend, robot: str, seq: int) -> bool:
    with backend._lock:
        return backend._links[robot].last_echo >= seq


def test_a_command_completing_the_set_ticks_at_once_even_after_a_clock_tick(cell_model):
    """At 1 Hz (1 s periods; a command tick may come half a period after the last tick):
    the left arm's command alone is applied by a clock tick; the right arm's command that
    follows is then a complete set by itself, applied half a period later rather than with
    the next clock tick a whole period later."""
    ep = free_endpoint()
    # 1 Hz, not faster: the bounds below are fractions of the period, and the stalls of a
    # loaded 2-core machine (0.1-0.2 s seen) must stay well inside them.
    period = 1.0
    sim = make_sim(
        cell_model, ZenohConfig(listen=(ep,)), rate_hz=1 / period, command_timeout_s=6 * period
    )
    # states come once a period: with the default 0.1 s state timeout the backend would fault
    # the links between ticks and suppress the commands (then an echo of an older command passes)
    backend = ZenohBackend(ROBOTS, ZenohConfig(connect=(ep,), state_timeout_s=4 * period))
    try:
        assert backend.wait_for_states(10.0)
        v = np.zeros(6)
        # Both arms commanded once, however their first commands are ticked (the first alone
        # is a full set of the arms commanded so far), so that from now on a set is both.
        for robot in ROBOTS:
            backend.send_joint_velocities(robot, v)
        seqs = {robot: backend._links[robot].command_seq for robot in ROBOTS}
        wait_until(lambda: all(_echoed(backend, r, seqs[r]) for r in ROBOTS), 6 * period)
        for robot in ROBOTS:
            backend.send_joint_velocities(robot, v)
        right_seq = backend._links["right_arm"].command_seq
        # A full set: one command tick, at most half a period after the last tick.
        assert wait_until(lambda: _echoed(backend, "right_arm", right_seq), 4 * period) < (
            0.8 * period
        )
        backend.send_joint_velocities("left_arm", v)
        left_seq = backend._links["left_arm"].command_seq
        # Not a full set: the clock tick (1.5 periods after the command tick) applies it.
        wait_until(lambda: _echoed(backend, "left_arm", left_seq), 4 * period)
        with sim._tick_lock:
            t_clock = sim._last
        t_send = time.monotonic()
        backend.send_joint_velocities("right_arm", v)
        right_seq = backend._links["right_arm"].command_seq
        wait_until(lambda: _echoed(backend, "right_arm", right_seq), 4 * period)
        with sim._tick_lock:
            t_tick = sim._last
        assert backend._links["right_arm"].commands_suppressed == 0
        # Half a period after the clock tick, not a whole one. (Timed from the sim's own ticks:
        # on a loaded machine the echo can reach the test late, and a command sent half a period
        # or more after the clock tick is rightly applied at once.)
        gap, sent_after = t_tick - t_clock, t_send - t_clock
        if sent_after < 0.4 * period:
            assert 0.4 * period < gap < 0.8 * period, (gap, sent_after)
        else:
            assert t_tick - t_send < 0.2 * period and gap >= 0.5 * period, (gap, sent_after)
    finally:
        backend.close()
        sim.stop()
