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
    assert s.estop and s.engaged is False and s.fault == "e-stop" and s.fault_code == "ESTOP"
    assert s.speed_scale == 1.0 and s.limited_by is None  # stopped, not slowed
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
    # It resumes from where the arms stopped, blending in (no jump), and gets there.
    first = max(np.abs(v).max() for v in back[0].commands.values())
    assert first < 0.1 * max(np.abs(v).max() for v in back[-1].commands.values()), first
    done = run(core, arms, 1500, goal, 20_000)[-1].snapshot
    assert np.linalg.norm(done.robots["left_arm"].actual_position - goal) < 2e-3


def test_targets_back_with_an_engage_resume_from_a_watchdog_trip(core, cell):
    """Engage and a fresh target in the same step after a trip: engage cleared the fault, so
    the resume finds none to clear, and tracking resumes."""
    arms = Arms(cell)
    run(core, arms, 50, HOME, commands=(Command.ENGAGE,))
    assert run(core, arms, 150)[-1].snapshot.fault_code == "WATCHDOG"
    out = run(core, arms, 3, HOME, 1000, commands=(Command.ENGAGE,))[-1]
    assert out.snapshot.engaged and out.snapshot.fault is None
    assert out.snapshot.robots["left_arm"].tracking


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


def test_a_map_that_fails_mid_run_is_a_control_fault_that_stops_every_arm(core, cell):
    from sim.core import MapInput

    from .maps import AffineTestMap

    class Failing(AffineTestMap):
        def _position(self, P):
            raise ValueError("the map's parameters went bad")

    arms = Arms(cell)
    run(core, arms, 100, HOME + np.array([0.05, 0.0, 0.0]), commands=(Command.ENGAGE,))
    bad = MapInput("right_arm", Failing(np.eye(3), np.zeros(3)), "bad")
    out = core.step(StepInputs(maps=(bad,), target=target(HOME, 500, 1.0)), arms.states(), DT)
    snap = out.snapshot
    assert snap.fault_code == "CONTROL" and not snap.engaged
    assert "the map's parameters went bad" in snap.fault
    assert snap.speed_scale == 1.0 and snap.limited_by is None
    assert all(not np.any(v) for v in out.commands.values())


def test_targets_show_while_the_arms_are_not_driven(core, cell):
    """Disengaged (before engaging, and after a disengage): each arm's target is still shown,
    mapped, so the operator can place the target first; nothing moves."""
    from sim.core import MapInput

    arms = Arms(cell)
    goal = HOME + np.array([0.02, 0.0, 0.0])
    core.step(StepInputs(maps=(MapInput("right_arm", shift(0.01), 7),)), arms.states(), DT)
    for commands in ((), (Command.ENGAGE,)):
        run(core, arms, 100, goal, commands=commands)
        out = run(core, arms, 3, goal, 500, commands=(Command.DISENGAGE,))[-1]
        snap = out.snapshot
        assert not snap.engaged and not snap.robots["left_arm"].tracking
        np.testing.assert_allclose(snap.robots["left_arm"].target_position, goal, atol=1e-12)
        np.testing.assert_allclose(
            snap.robots["right_arm"].target_position, goal + np.array([0.01, 0, 0]), atol=1e-12
        )


def test_a_missing_joint_state_stops_every_arm_unscaled(core, cell):
    arms = Arms(cell)
    run(core, arms, 50, HOME, commands=(Command.ENGAGE,))
    states = arms.states()
    del states["right_arm"]
    inputs = StepInputs(target=target(HOME, 60, core.loop_time_s), gripper={"right_arm": 0.3})
    out = core.step(inputs, states, DT)
    snap = out.snapshot
    assert snap.fault == "backend: no joint state" and not snap.engaged
    assert snap.speed_scale == 1.0 and snap.limited_by is None
    assert out.gripper == {"right_arm": 0.3}  # a gripper command still goes out
    assert not any(r.limited for r in snap.robots.values())
    assert all(not np.any(v) for v in out.commands.values())


def test_joint_states_the_model_cannot_take_are_a_backend_fault(core, cell):
    arms = Arms(cell)
    run(core, arms, 50, HOME, commands=(Command.ENGAGE,))
    states = arms.states()
    bad = states["right_arm"]
    states["right_arm"] = JointState("right_arm", (), bad.positions[:5], np.zeros(5), 0.0, 0)
    inputs = StepInputs(target=target(HOME, 60, core.loop_time_s), gripper={"right_arm": 0.3})
    out = core.step(inputs, states, DT)
    snap = out.snapshot
    assert snap.fault_code == "BACKEND" and not snap.engaged
    assert snap.speed_scale == 1.0 and snap.limited_by is None
    assert out.gripper == {"right_arm": 0.3}
    # The model's own words: the 5 positions do not fit its 6 joints.
    assert snap.fault.startswith("backend: ") and "shape (5,)" in snap.fault, snap.fault
    assert all(not np.any(v) for v in out.commands.values())


def test_a_latched_estop_stays_the_headline_when_the_arms_answer_again(core, cell):
    arms = Arms(cell)
    run(core, arms, 10, HOME, commands=(Command.ENGAGE,))
    core.step(StepInputs(commands=(Command.ESTOP,)), arms.states(), DT)
    states = arms.states()
    del states["right_arm"]
    assert core.step(StepInputs(), states, DT).snapshot.fault_code == "ESTOP"  # the e-stop stays
    core.fault_now(Fault.BACKEND, "send failed")  # not shown over the latched e-stop either
    snap = run(core, arms, 3)[-1].snapshot
    assert snap.estop and snap.fault == "e-stop" and snap.fault_code == "ESTOP"


def test_a_stale_target_stops_feeding_its_velocity_forward(cell, paper_ik_model):
    """Targets moving at 5 cm/s, then none (the last one stands, the watchdog far off): once
    the target is stale its velocity no longer feeds forward, and the arm settles on it."""
    core = ControlCore(cell, LoopConfig(watchdog_timeout_s=5.0), ik_model=paper_ik_model)
    arms = Arms(cell)
    run(core, arms, 50, HOME, commands=(Command.ENGAGE,))
    v = np.array([0.05, 0.0, 0.0])
    for i in range(500):
        p = HOME + v * (i * DT)
        tgt = target(p, 100 + i, core.loop_time_s)
        arms.apply(core.step(StepInputs(target=tgt), arms.states(), DT).commands)
    np.testing.assert_allclose(core.target_velocity[0], v, rtol=1e-6)
    snap = run(core, arms, 500)[-1].snapshot  # 1 s without targets
    assert snap.engaged and snap.fault is None
    assert np.linalg.norm(snap.robots["left_arm"].actual_position - p) < 5e-4


def _turned(angle_rad: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_rotvec([0.0, 0.0, angle_rad])
    return (turn * Rotation.from_quat(DOWN, scalar_first=True)).as_quat(scalar_first=True)


@pytest.mark.parametrize("filter_s", [0.0, 0.001, 0.02])
def test_the_feed_forward_is_the_target_velocity_filtered_then_zero_once_stale(
    cell, paper_ik_model, filter_s
):
    """First order: each step moves the feed-forward alpha = min(1, dt / filter_s) of the way
    to the target's velocity (alpha 1 without a filter); a target older than 3 intervals (at
    least 50 ms) feeds nothing forward, linear or angular."""
    core = ControlCore(cell, LoopConfig(feedforward_filter_s=filter_s), ik_model=paper_ik_model)
    arms = Arms(cell)
    v, w = np.array([0.05, 0.0, 0.0]), 0.5  # m/s, rad/s about z
    alpha = 1.0 if filter_s == 0 else min(1.0, DT / filter_s)
    want_v, want_w = np.zeros(3), np.zeros(3)
    for i in range(5):
        tgt = TargetInput(HOME + v * i * DT, _turned(w * i * DT), seq=i + 1, received_s=i * DT)
        core.step(StepInputs(target=tgt), arms.states(), DT)
        if i > 0:  # the first target has no velocity yet
            want_v = want_v + alpha * (v - want_v)
            want_w = want_w + alpha * (np.array([0.0, 0.0, w]) - want_w)
        got_v, got_w = core.feedforward_velocity
        np.testing.assert_allclose(got_v, want_v, rtol=1e-9, atol=1e-12, err_msg=str(i))
        np.testing.assert_allclose(got_w, want_w, rtol=1e-6, atol=1e-9, err_msg=str(i))
    # No more targets: fresh for 3 intervals (here the 50 ms floor), then stale.
    for _ in range(round(0.05 / DT) - 4):
        core.step(StepInputs(), arms.states(), DT)
    assert np.linalg.norm(core.feedforward_velocity[0]) > 0.9 * np.linalg.norm(want_v)
    for _ in range(round(0.3 / DT)):  # then only the filter's decay (0.9^150 with 20 ms)
        core.step(StepInputs(), arms.states(), DT)
    v_ff, w_ff = core.feedforward_velocity
    assert np.linalg.norm(v_ff) < 1e-3 * np.linalg.norm(v) and np.linalg.norm(w_ff) < 1e-3 * w


def test_a_slow_stream_goes_stale_after_three_of_its_intervals(cell, paper_ik_model):
    """Targets every 24 ms (12 steps): stale after 3 x 24 = 72 ms without one, not at 60 ms."""
    core = ControlCore(cell, LoopConfig(feedforward_filter_s=0.0), ik_model=paper_ik_model)
    arms = Arms(cell)
    v = np.array([0.0, 0.02, 0.0])
    for i in range(4):
        tgt = TargetInput(HOME + v * i * 0.024, DOWN, seq=i + 1, received_s=i * 0.024)
        core.step(StepInputs(target=tgt), arms.states(), DT)
        for _ in range(11):
            core.step(StepInputs(), arms.states(), DT)
    # The last target is 11 steps (22 ms) old; at 60 ms it still feeds forward, at 80 ms not.
    for _ in range(19):
        core.step(StepInputs(), arms.states(), DT)
    np.testing.assert_allclose(core.feedforward_velocity[0], v, rtol=1e-9)
    for _ in range(10):
        core.step(StepInputs(), arms.states(), DT)
    assert not core.feedforward_velocity[0].any()


def test_engaged_before_any_target_the_primary_holds_where_it_is(core, cell):
    arms = Arms(cell)
    outs = run(core, arms, 50, commands=(Command.ENGAGE,))  # no target, 0.1 s: watchdog 0.2 s
    snap = outs[-1].snapshot
    assert snap.engaged and snap.fault is None
    left = snap.robots["left_arm"]
    assert left.tracking and snap.robots["right_arm"].tracking  # driven, holding still
    first = outs[0].snapshot  # from the engaging step on, not only once a target came
    assert first.engaged and first.fault is None and first.robots["left_arm"].tracking
    np.testing.assert_allclose(snap.operator_position, left.actual_position, atol=1e-9)
    np.testing.assert_allclose(left.target_position, left.actual_position, atol=1e-6)
    assert max(np.abs(v).max() for v in outs[-1].commands.values()) < 1e-6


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
    assert all(0 <= v < 1.0 for v in idle.parts_s.values()), idle.parts_s  # durations [s]
    core.step(StepInputs(maps=(MapInput("right_arm", shift(0.01), 7),)), arms.states(), DT)
    out = run(core, arms, 3, HOME, commands=(Command.ENGAGE,))[-1]
    assert all(0 < out.parts_s[k] < 1.0 for k in STEP_PARTS), out.parts_s
    stopped = core.step(StepInputs(commands=(Command.ESTOP,)), arms.states(), DT)
    assert stopped.parts_s["ik_solve"] == 0.0 and stopped.parts_s["ik_fk"] > 0
