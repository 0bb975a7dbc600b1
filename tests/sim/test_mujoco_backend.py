"""MujocoBackend behind the RobotBackend interface: states, velocity and gripper commands."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from sim import BackendError, JointState, MujocoBackend, RobotBackend
from sim.config import UR_JOINTS


def test_is_a_robot_backend(backend):
    assert isinstance(backend, RobotBackend)
    assert backend.robots == ("left_arm", "right_arm")
    assert backend.joint_names("right_arm") == UR_JOINTS


def test_starts_at_home_at_rest(backend, cell):
    s = backend.read_state("left_arm")
    assert isinstance(s, JointState)
    np.testing.assert_allclose(s.positions, cell.primary.home_q)
    np.testing.assert_allclose(s.velocities, 0.0)
    assert s.gripper == pytest.approx(0.0, abs=1e-6)


def test_tracks_joint_velocity_commands(backend, cell):
    v = np.array([0.3, -0.2, 0.25, 0.1, -0.3, 0.5])
    backend.send_joint_velocities("right_arm", v)
    seq0 = backend.read_state("right_arm").seq
    for _ in range(250):
        backend.step(0.002)
    s = backend.read_state("right_arm")
    assert s.seq == seq0 + 250
    np.testing.assert_allclose(s.velocities, v, atol=0.01)
    # 0.5 s at v, minus the servo's few-millisecond rise.
    np.testing.assert_allclose(s.positions - cell.arms[1].home_q, 0.5 * v, atol=0.01)
    # The other arm did not move.
    np.testing.assert_allclose(backend.read_state("left_arm").velocities, 0.0, atol=1e-4)
    backend.send_joint_velocities("right_arm", np.zeros(6))
    for _ in range(25):
        backend.step(0.002)
    np.testing.assert_allclose(backend.read_state("right_arm").velocities, 0.0, atol=5e-3)
    assert backend.warnings() == {}


def test_gripper_closes(backend):
    backend.send_gripper("left_arm", 1.0)
    for _ in range(500):
        backend.step(0.002)
    assert backend.read_state("left_arm").gripper > 0.9
    assert backend.read_state("right_arm").gripper < 0.05


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda b: b.read_state("middle_arm"), "unknown robot 'middle_arm'"),
        (lambda b: b.send_joint_velocities("left_arm", np.zeros(5)), r"takes \(6,\)"),
        (lambda b: b.send_joint_velocities("left_arm", np.full(6, np.nan)), "non-finite"),
        (lambda b: b.send_gripper("left_arm", 1.5), r"\[0, 1\]"),
        (lambda b: b.step(0.0), "dt_s"),
    ],
)
def test_bad_commands_are_refused(backend, call, message):
    with pytest.raises(BackendError, match=message):
        call(backend)


def test_close_stops_and_refuses(cell, paper_model):
    b = MujocoBackend(cell, paper_model)
    b.send_joint_velocities("left_arm", np.full(6, 0.2))
    b.close()
    b.close()  # idempotent
    with pytest.raises(BackendError, match="closed"):
        b.send_joint_velocities("left_arm", np.zeros(6))
    with pytest.raises(BackendError, match="closed"):
        b.step(0.002)


def test_reads_while_another_thread_steps(backend):
    stop = threading.Event()

    def stepper():
        backend.send_joint_velocities("left_arm", np.full(6, 0.1))
        while not stop.is_set():
            backend.step(0.002)

    t = threading.Thread(target=stepper)
    t.start()
    try:
        seqs = [backend.read_state("left_arm").seq for _ in range(200)]
    finally:
        stop.set()
        t.join(5)
    assert seqs == sorted(seqs)
    assert np.all(np.isfinite(backend.qpos()))
