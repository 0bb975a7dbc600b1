"""The controller's pure step, tick by tick: no thread, no clock, no backend.

Joint states are made here and integrated kinematically (q += qd * dt), so every test sees
exactly what one `step` decides from its inputs.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sim import LoopConfig
from sim.backend import JointState
from sim.config import DOWN_WXYZ, HOME_TCP_M
from sim.core import Command, ControlCore, StepInputs, TargetInput
from sim.errors import TargetError
from sim.faults import Fault

from .maps import shift

DOWN = np.array(DOWN_WXYZ)
HOME = np.array(HOME_TCP_M)
DT = 1.0 / 500.0


class Arms:
    """Joint positions of every arm, integrated from the core's commands."""

    def __init__(self, cell, names=None):
        self.q = {a.name: np.array(a.home_q) for a in cell.arms if names is None or a.name in names}
        self.seq = 0

    def states(self):
        self.seq += 1
        return {
            r: JointState(r, (), q.copy(), np.zeros(6), 0.0, self.seq) for r, q in self.q.items()
        }

    def apply(self, commands):
        for r, v in commands.items():
            self.q[r] = self.q[r] + np.asarray(v) * DT


@pytest.fixture
def core(cell, paper_ik_model):
    return ControlCore(cell, LoopConfig(), ik_model=paper_ik_model)


def target(p, seq, t):
    return TargetInput(np.asarray(p, float), DOWN, seq=seq, stamp_s=1000.0 + t, received_s=t)


def run(core, arms, n, p=None, first_seq=1, commands=()):
    """n steps streaming target p each tick (None: no targets); returns the outputs."""
    outs = []
    for i in range(n):
        t = core.loop_time_s
        tgt = None if p is None else target(p, first_seq + i, t)
        inputs = StepInputs(target=tgt, commands=commands if i == 0 else ())
        out = core.step(inputs, arms.states(), DT)
        arms.apply(out.commands)
        outs.append(out)
    return outs


def test_engaged_primary_reaches_its_target_tick_by_tick(core, cell):
    arms = Arms(cell)
    goal = HOME + np.array([0.05, -0.03, 0.02])
    outs = run(core, arms, 1500, goal, commands=(Command.ENGAGE,))
    snap = outs[-1].snapshot
    assert snap.engaged and snap.fault is None and snap.fault_code is None
    primary = snap.robots["left_arm"]
    assert np.linalg.norm(primary.actual_position - goal) < 2e-3
    # the follower (identity map) goes to the same workspace pose
    assert np.linalg.norm(snap.robots["right_arm"].actual_position - goal) < 2e-3
    assert snap.target_seq == 1500 and snap.target_stamp_s == pytest.approx(1000 + 1499 * DT)
    # seq counts steps and the loop clock advances dt per step
    assert snap.seq == 1500 and snap.loop_time_s == pytest.approx(1499 * DT)


def test_same_inputs_same_commands(cell, paper_ik_model):
    a = ControlCore(cell, LoopConfig(), ik_model=paper_ik_model)
    b = ControlCore(cell, LoopConfig(), ik_model=paper_ik_model)
    goal = HOME + np.array([0.04, 0.0, 0.0])
    out_a = run(a, Arms(cell), 200, goal, commands=(Command.ENGAGE,))
    out_b = run(b, Arms(cell), 200, goal, commands=(Command.ENGAGE,))
    for x, y in zip(out_a, out_b, strict=True):
        for r in x.commands:
            assert np.array_equal(x.commands[r], y.commands[r])


def test_estop_zeroes_in_the_same_step_and_latches(core, cell):
    arms = Arms(cell)
    goal = HOME + np.array([0.08, 0.0, 0.0])
    outs = run(core, arms, 200, goal, commands=(Command.ENGAGE,))
    assert max(np.abs(v).max() for v in outs[-1].commands.values()) > 1e-3
    inputs = StepInputs(target=target(goal, 500, 1.0), commands=(Command.ESTOP,))
    out = core.step(inputs, arms.states(), DT)
    assert all(not np.any(v) for v in out.commands.values())
    s = out.snapshot
    assert s.estop and not s.engaged and s.fault == "e-stop" and s.fault_code == "ESTOP"
    # engage is ignored while latched (the runner refuses it before it gets here)
    out = run(core, arms, 10, goal, 600, commands=(Command.ENGAGE,))[-1]
    assert out.snapshot.estop and not out.snapshot.engaged
    assert all(not np.any(v) for v in out.commands.values())
    out = run(core, arms, 1, goal, 700, commands=(Command.RESET,))[-1]
    assert not out.snapshot.estop and not out.snapshot.engaged and out.snapshot.fault is None


def test_watchdog_ramps_down_and_resumes(core, cell):
    arms = Arms(cell)
    goal = HOME + np.array([0.1, 0.0, 0.0])
    run(core, arms, 150, goal, commands=(Command.ENGAGE,))
    silent = run(core, arms, 300, None)  # 0.6 s without targets
    tripped = next(i for i, o in enumerate(silent) if o.snapshot.fault is not None)
    assert tripped == pytest.approx(0.2 / DT, abs=2)
    assert silent[tripped].snapshot.fault_code == "WATCHDOG"
    assert silent[tripped].snapshot.fault.startswith("watchdog: no primary target for")
    speeds = [max(np.abs(v).max() for v in o.commands.values()) for o in silent[tripped:]]
    assert speeds[0] > 0 and all(b <= a + 1e-12 for a, b in itertools.pairwise(speeds))
    assert speeds[int(0.25 / DT) + 1] == 0.0  # stop_decel_s
    back = run(core, arms, 5, goal, 10_000)
    assert back[-1].snapshot.fault is None and back[-1].snapshot.engaged


@pytest.mark.parametrize("code", [Fault.BACKEND, Fault.SERVER_SILENT])
def test_a_runner_fault_stops_every_arm_and_needs_engage(core, cell, code):
    arms = Arms(cell)
    goal = HOME + np.array([0.05, 0.0, 0.0])
    run(core, arms, 100, goal, commands=(Command.ENGAGE,))
    out = core.step(StepInputs(fault=(code, "it went quiet")), arms.states(), DT)
    assert all(not np.any(v) for v in out.commands.values())
    assert out.snapshot.fault == f"{code.value}: it went quiet"
    assert out.snapshot.fault_code == code.name and not out.snapshot.engaged
    out = run(core, arms, 20, goal, 5000)[-1]
    assert not out.snapshot.engaged
    if code is Fault.BACKEND:  # clears by itself once states flow; still disengaged
        assert out.snapshot.fault is None
    else:  # latched until reset
        assert out.snapshot.fault_code == "SERVER_SILENT"
        out = run(core, arms, 1, goal, 6000, commands=(Command.RESET,))[-1]
        assert out.snapshot.fault is None


def test_a_fault_latched_between_steps_is_reported_by_the_next(core, cell):
    """fault_now (the runner could not send a tick's commands): the next step stops every arm
    and names the fault's code and detail."""
    arms = Arms(cell)
    goal = HOME + np.array([0.05, 0.0, 0.0])
    run(core, arms, 100, goal, commands=(Command.ENGAGE,))
    core.fault_now(Fault.BACKEND, "send failed: link down")
    out = core.step(StepInputs(target=target(goal, 9000, core.loop_time_s)), arms.states(), DT)
    assert out.snapshot.fault_code == "BACKEND" and not out.snapshot.engaged
    assert out.snapshot.fault == f"{Fault.BACKEND.value}: send failed: link down"
    assert all(not np.any(v) for v in out.commands.values())


def test_missing_joint_state_is_a_backend_fault(core, cell):
    arms = Arms(cell)
    states = arms.states()
    del states["right_arm"]
    out = core.step(StepInputs(commands=(Command.ENGAGE,)), states, DT)
    assert out.snapshot.fault_code == "BACKEND" and not out.snapshot.engaged


def test_a_missing_joint_state_stops_every_arm_unscaled(core, cell):
    arms = Arms(cell)
    run(core, arms, 50, HOME, commands=(Command.ENGAGE,))
    states = arms.states()
    del states["right_arm"]
    out = core.step(StepInputs(target=target(HOME, 60, core.loop_time_s)), states, DT)
    snap = out.snapshot
    assert snap.fault == "backend: no joint state" and not snap.engaged
    assert snap.speed_scale == 1.0 and snap.limited_by is None
    assert not any(r.limited for r in snap.robots.values())
    assert all(not np.any(v) for v in out.commands.values())


def test_joint_states_the_model_cannot_take_are_a_backend_fault(core, cell):
    arms = Arms(cell)
    run(core, arms, 50, HOME, commands=(Command.ENGAGE,))
    states = arms.states()
    bad = states["right_arm"]
    states["right_arm"] = JointState("right_arm", (), bad.positions[:5], np.zeros(5), 0.0, 0)
    out = core.step(StepInputs(target=target(HOME, 60, core.loop_time_s)), states, DT)
    snap = out.snapshot
    assert snap.fault_code == "BACKEND" and not snap.engaged
    # The model's own words: the 5 positions do not fit its 6 joints.
    assert snap.fault.startswith("backend: ") and "shape (5,)" in snap.fault, snap.fault
    assert all(not np.any(v) for v in out.commands.values())


def test_the_gripper_command_stays_in_the_snapshot_until_the_next(core, cell):
    arms = Arms(cell)
    out = core.step(StepInputs(gripper={"right_arm": 0.7}), arms.states(), DT)
    assert out.gripper == {"right_arm": 0.7}
    assert out.snapshot.robots["right_arm"].gripper_command == 0.7
    later = run(core, arms, 3)[-1]
    assert later.gripper == {} and later.snapshot.robots["right_arm"].gripper_command == 0.7
    assert math.isnan(later.snapshot.robots["left_arm"].gripper_command)  # none sent


def test_the_target_shows_its_source(core, cell):
    arms = Arms(cell)
    tgt = TargetInput(HOME, DOWN, seq=3, received_s=0.0, source="ws", received_wall_s=12.5)
    snap = core.step(StepInputs(target=tgt), arms.states(), DT).snapshot
    assert (snap.operator_source, snap.operator_stamp_s, snap.target_seq) == ("ws", 12.5, 3)


def _velocity_after(core, arms, targets):
    """Step once per (position, wxyz, received_s); the core's raw target velocity after."""
    for i, (p, q, t) in enumerate(targets):
        tgt = TargetInput(np.asarray(p, float), np.asarray(q, float), seq=i + 1, received_s=t)
        core.step(StepInputs(target=tgt), arms.states(), DT)
    return core.target_velocity


def test_the_target_velocity_is_measured_over_at_least_half_a_tick(cell, paper_ik_model):
    """A burst of targets closer than half a tick (after a stall) keeps the old baseline: its
    timing noise would make huge velocities; half a tick or more is a measurement."""
    step = np.array([0.001, 0.0, 0.0])
    for t0 in (0.0, 10.0):
        core = ControlCore(cell, LoopConfig(), ik_model=paper_ik_model)
        arms = Arms(cell)
        v, w = _velocity_after(core, arms, [(HOME, DOWN, t0), (HOME + step, DOWN, t0 + 0.4 * DT)])
        assert not v.any() and not w.any(), t0  # 0.4 tick after the first: no estimate yet
    core = ControlCore(cell, LoopConfig(), ik_model=paper_ik_model)
    v, _ = _velocity_after(core, Arms(cell), [(HOME, DOWN, 0.0), (HOME + step, DOWN, 0.5 * DT)])
    np.testing.assert_allclose(v, step / (0.5 * DT), rtol=1e-12)


def test_the_target_velocity_is_linear_and_angular_and_capped(cell, paper_ik_model):
    from scipy.spatial.transform import Rotation

    cfg = LoopConfig(max_speed_mps=0.25)
    core = ControlCore(cell, cfg, ik_model=paper_ik_model)
    turn = Rotation.from_rotvec([0.0, 0.0, 0.01])  # 0.01 rad about z in one tick
    down = Rotation.from_quat(DOWN, scalar_first=True)
    q2 = (turn * down).as_quat(scalar_first=True)
    dp = np.array([0.0002, -0.0001, 0.0])  # 0.11 m/s: under the cap
    v, w = _velocity_after(core, Arms(cell), [(HOME, DOWN, 0.0), (HOME + dp, q2, DT)])
    np.testing.assert_allclose(v, dp / DT, rtol=1e-9)
    np.testing.assert_allclose(w, [0.0, 0.0, 0.01 / DT], rtol=1e-9, atol=1e-9)
    # A jump of 5 cm in one tick (25 m/s): the estimate is a hint, capped at 4 x 0.25 m/s.
    core = ControlCore(cell, cfg, ik_model=paper_ik_model)
    jump = np.array([0.03, 0.04, 0.0])
    v, _ = _velocity_after(core, Arms(cell), [(HOME, DOWN, 0.0), (HOME + jump, DOWN, DT)])
    np.testing.assert_allclose(v, jump / 0.05 * 1.0, rtol=1e-12)
    assert np.linalg.norm(v) == pytest.approx(4 * 0.25)


def test_follower_only_core_maps_the_primary_target(cell, paper_ik_model):
    # A controller of the follower alone: it maps the primary target, drives only its arm.
    core = ControlCore(cell, LoopConfig(), arms=("right_arm",))
    arms = Arms(cell, ("right_arm",))
    assert core.role("right_arm") == "follower" and core.role("left_arm") is None
    goal = HOME + np.array([0.0, 0.0, 0.02])
    m = shift(0.03)
    from sim.core import MapInput

    core.step(StepInputs(maps=(MapInput("right_arm", m, "m1"),)), arms.states(), DT)
    outs = run(core, arms, 1500, goal, commands=(Command.ENGAGE,))
    snap = outs[-1].snapshot
    assert set(snap.robots) == {"right_arm"} and set(outs[-1].commands) == {"right_arm"}
    assert snap.robots["right_arm"].map_id == "m1"
    want = goal + np.array([0.03, 0.0, 0.0])
    assert np.linalg.norm(snap.robots["right_arm"].actual_position - want) < 2e-3


def test_check_target_names_the_problem(core):
    with pytest.raises(TargetError, match="outside the workspace box"):
        core.check_target([3.0, 0.3, 1.1], DOWN)
    with pytest.raises(TargetError, match="unit quaternion"):
        core.check_target(HOME, [1.0, 1.0, 0.0, 0.0])
    p, q = core.check_target(HOME, DOWN)
    assert np.allclose(p, HOME) and math.isclose(float(np.linalg.norm(q)), 1.0)


def test_each_step_times_its_own_parts(core, cell):
    """parts_s names every part; no target: no maps and no QP; tracking: every part runs;
    an e-stopped step still times FK and the snapshot."""
    from sim.core import STEP_PARTS, MapInput

    arms = Arms(cell)
    idle = core.step(StepInputs(), arms.states(), DT)
    assert tuple(idle.parts_s) == STEP_PARTS
    assert idle.parts_s["ik_solve"] == 0.0 and idle.parts_s["maps"] == 0.0
    assert idle.parts_s["ik_fk"] > 0 and idle.parts_s["output"] > 0
    core.step(StepInputs(maps=(MapInput("right_arm", shift(0.01), 7),)), arms.states(), DT)
    out = run(core, arms, 3, HOME, commands=(Command.ENGAGE,))[-1]
    assert all(out.parts_s[k] > 0 for k in STEP_PARTS), out.parts_s
    stopped = core.step(StepInputs(commands=(Command.ESTOP,)), arms.states(), DT)
    assert stopped.parts_s["ik_solve"] == 0.0 and stopped.parts_s["ik_fk"] > 0
