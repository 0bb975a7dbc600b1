"""A `ZenohBackend` in this process -> the real zenoh-bridge-ros2dds -> DDS -> the DDS driver:
the bytes replica puts on Zenoh are what a ROS 2 node decodes, and back."""

from __future__ import annotations

import time

import numpy as np
import pytest

from sim.zenoh_backend import ZenohBackend
from sim.zenoh_session import UR_JOINT_NAMES, ZenohConfig

pytestmark = pytest.mark.interop

ROBOTS = ("left_arm", "right_arm")
# These checks are about the bytes, not fault timing (test_serve_through_bridge has that): a
# 100 ms stall of this busy machine would fault the arm, suppress commands and break the count.
PATIENT_S = 2.0


def _drive(backend: ZenohBackend, seconds: float, rate_hz: float = 500.0) -> dict[str, list]:
    """Distinct commands for both arms at rate_hz; what was sent, per arm, in order."""
    sent: dict[str, list] = {r: [] for r in ROBOTS}
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        for i, robot in enumerate(ROBOTS):
            # wrist_3 turns (so the twin visibly moves); the rest carries a counter, so each
            # command differs from every other in all six values.
            v = np.array([1e-6 * k, -2e-6 * k, 3e-6 * k, -1e-6 * k, 2e-6 * k, 0.4 - 0.1 * i])
            backend.send_joint_velocities(robot, v)
            sent[robot].append(v.tolist())
        k += 1
        time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
    return sent


def test_commands_arrive_exactly_and_states_come_back(dds_cell):
    cell = dds_cell()
    cell.start_bridge()
    cell.start_driver()
    backend = ZenohBackend(ROBOTS, ZenohConfig(connect=(cell.endpoint,), state_timeout_s=PATIENT_S))
    try:
        assert backend.wait_for_states(30.0), backend.health()
        q0 = {r: backend.read_state(r).positions.copy() for r in ROBOTS}
        sent = _drive(backend, 1.0)
        time.sleep(0.05)
        q1 = {r: backend.read_state(r).positions.copy() for r in ROBOTS}
        backend.send_gripper("right_arm", 0.6)
        time.sleep(1.0)
        grip = backend.read_state("right_arm").gripper
        health = backend.health()
    finally:
        backend.close()
    record = cell.stop_driver()
    for robot in ROBOTS:
        decoded = [c["data"] for c in record["commands"] if c["robot"] == robot]
        # Everything replica sent, bit for bit, in order, none lost; after it at most the
        # best-effort zero of close().
        assert decoded[: len(sent[robot])] == sent[robot]
        assert decoded[len(sent[robot]) :] in ([], [[0.0] * 6])
        assert record["robots"][robot]["commands_rejected"] == 0
    # The twin moved as commanded: ~0.4 and ~0.3 rad/s on wrist_3 for 1 s, the rest ~still.
    for i, robot in enumerate(ROBOTS):
        dq = q1[robot] - q0[robot]
        assert dq[5] == pytest.approx(0.4 - 0.1 * i, abs=0.08), dq
        assert np.all(np.abs(dq[:5]) < 0.01), dq
    assert 0.5 < grip <= 0.65, grip
    # At 500 Hz and without gaps: states through the bridge carry no attachment, the header
    # stamps are what the backend checks, and none of them broke.
    for h in health.robots:
        assert h.states_malformed == 0 and h.commands_suppressed == 0, h
        assert h.states_received > 400, h


def test_namespace_prefix_and_joint_names_in_any_order(dds_cell):
    cell = dds_cell("/cell1")
    cell.start_bridge()
    driver = cell.start_driver("--joint-order", "shuffled")
    ready = next(ln for ln in driver.lines if ln.startswith("dds-driver: ready"))
    wire = ready.split("joints=")[1].strip().split(",")
    names = [*UR_JOINT_NAMES, "gripper"]
    assert wire != names and sorted(wire) == sorted(names)
    plain = ZenohBackend(ROBOTS, ZenohConfig(connect=(cell.endpoint,)))
    backend = ZenohBackend(
        ROBOTS,
        ZenohConfig(connect=(cell.endpoint,), namespace_prefix="cell1", state_timeout_s=PATIENT_S),
    )
    try:
        assert backend.health().robots[0].state_key == "cell1/left_arm/joint_states"
        assert backend.wait_for_states(30.0), backend.health()
        assert not plain.wait_for_states(0.5)  # the bridge's namespace is in every key
        q0 = backend.read_state("right_arm").positions.copy()
        sent = _drive(backend, 0.5)
        time.sleep(0.05)
        q1 = backend.read_state("right_arm").positions.copy()
    finally:
        plain.close()
        backend.close()
    # Matched by name: the wrist_3 joint moved, wherever the driver put it in the message.
    dq = q1 - q0
    assert dq[5] == pytest.approx(0.3 * 0.5, abs=0.05), dq
    assert np.all(np.abs(dq[:5]) < 0.01), dq
    record = cell.stop_driver()
    decoded = [c["data"] for c in record["commands"] if c["robot"] == "right_arm"]
    assert decoded[: len(sent["right_arm"])] == sent["right_arm"]
