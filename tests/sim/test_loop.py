"""The control loop in the twin, stepped faster than real time with run_ticks."""

from __future__ import annotations

import numpy as np
import pytest

import mapping
from sim import (
    AdmissionError,
    CellConfig,
    ControlLoop,
    LoopConfig,
    MujocoBackend,
    SimError,
    TargetError,
    build_model,
)
from sim.config import (
    DOWN_WXYZ,
    EXP1_LEFT,
    EXP1_RIGHT,
    EXP2_LEFT,
    EXP2_RIGHT,
    HOME_TCP_M,
    arm_at,
)
from sim.ik import IkSolver
from tests.capabilities import os_allows_nice

from .maps import AffineTestMap, NonFiniteBeyond, scaled_about, shift

DOWN = np.array(DOWN_WXYZ)
HOME = np.array(HOME_TCP_M)


def ticks(seconds: float, rate_hz: float = 500.0) -> int:
    return round(seconds * rate_hz)


def hold(loop: ControlLoop, p: np.ndarray, seconds: float, q: np.ndarray = DOWN):
    """Stream the same primary target every tick for `seconds`; returns the snapshots."""
    snaps = []
    for _ in range(ticks(seconds, loop.config.rate_hz)):
        loop.set_primary_target(p, q)
        snaps.append(loop.run_ticks(1))
    return snaps


def engaged_at_home(make_loop, **config):
    loop, backend = make_loop(**config)
    loop.set_primary_target(HOME, DOWN)
    loop.engage()
    hold(loop, HOME, 0.1)
    return loop, backend


def test_ik_converges_from_home_to_every_keypoint(cell, paper_ik_model):
    """Experiments 1 and 2, both columns, gripper pointing down."""
    ik = IkSolver(
        cell,
        kp=2.0,
        dt_s=0.002,
        damping=0.05,
        orientation_cost=0.5,
        max_joint_speed_rps=3.0,
        model=paper_ik_model,
    )
    tables = ((cell.arms[0], EXP1_LEFT), (cell.arms[1], EXP1_RIGHT))
    tables += ((cell.arms[0], EXP2_LEFT), (cell.arms[1], EXP2_RIGHT))
    for arm, table in tables:
        for p_ws in table.values():
            q = {a.name: np.array(a.home_q) for a in cell.arms}
            goal = np.array(p_ws) + arm.T_world_workspace[:3, 3]
            for _ in range(150):  # 150 steps of 80 ms with the kp = 2 law: 0.84^150 ~ 1e-11
                ik.set_joint_positions(q)
                result = ik.solve({arm.name: (goal, DOWN)})
                q[arm.name] = q[arm.name] + 0.08 * result.velocities[arm.name]
            ik.set_joint_positions(q)
            p, wxyz = ik.tcp_pose(arm.name)
            assert np.linalg.norm(p - goal) < 1e-4, (arm.name, p_ws)
            assert abs(float(np.dot(wxyz, DOWN))) > 1 - 1e-6


def test_follower_settles_on_the_mapped_target(make_loop, cell):
    loop, backend = engaged_at_home(make_loop)
    m = mapping.fit("rdiff", cell.primary.keypoint_array(), cell.followers[0].keypoint_array())
    loop.set_follower_map("right_arm", m, map_id="m1")
    p = np.array(EXP1_LEFT["yellow"])
    snaps = hold(loop, p, 4.0)
    s = snaps[-1]
    want = m.position(p)
    follower = s.robots["right_arm"]
    assert follower.map_id == "m1"
    np.testing.assert_allclose(follower.target_position, want, atol=1e-9)
    assert np.linalg.norm(follower.actual_position - want) < 1e-3
    assert np.linalg.norm(s.robots["left_arm"].actual_position - p) < 1e-3
    # The map brings the follower to its own yellow keypoint (up to the map's fit error).
    assert np.linalg.norm(follower.actual_position - cell.followers[0].keypoints["yellow"]) < (
        m.report.error_max_m + 2e-3
    )
    assert s.fault is None and s.engaged
    assert backend.warnings() == {}


def test_speed_limit_scales_every_arm_and_says_so(make_loop):
    loop, _ = engaged_at_home(make_loop, max_speed_mps=0.25)
    loop.set_follower_map("right_arm", scaled_about(HOME, 3.0), map_id="steep", force=True)
    hold(loop, HOME, 1.2)  # finish the map blend (the map is the identity at HOME)
    # The primary moves at ~0.15 m/s: the 3x map asks ~0.45 m/s of the follower.
    snaps = []
    for k in range(ticks(1.0)):
        p = HOME + np.array([0.0, 0.15 * (k + 1) / 500, 0.0])
        loop.set_primary_target(p, DOWN)
        snaps.append(loop.run_ticks(1))
    follower_speed = max(s.robots["right_arm"].speed_mps for s in snaps)
    commanded = max(s.robots["right_arm"].commanded_mps for s in snaps)
    assert commanded <= 0.25 + 1e-6
    assert follower_speed <= 0.25 * 1.05
    limited = [s for s in snaps if s.speed_scale < 1]
    assert len(limited) > len(snaps) // 2
    assert all(s.robots["left_arm"].limited and s.robots["right_arm"].limited for s in limited)
    assert "right_arm tcp speed" in limited[-1].limited_by
    # The command stays continuous while the scale bites (no step in speed).
    cmd = np.array([s.robots["right_arm"].commanded_mps for s in snaps])
    assert np.max(np.abs(np.diff(cmd))) < 0.05


def test_watchdog_stops_every_arm_and_says_why(make_loop):
    loop, _ = engaged_at_home(make_loop, watchdog_timeout_s=0.2, stop_decel_s=0.2)
    for k in range(ticks(0.5)):  # moving, so the arms have speed to lose
        loop.set_primary_target(HOME + np.array([0.0, 0.1 * (k + 1) / 250, 0.0]), DOWN)
        loop.run_ticks(1)
    moving = loop.snapshot()
    assert moving.robots["right_arm"].speed_mps > 0.05
    snaps = [loop.run_ticks(1) for _ in range(ticks(0.6))]  # no targets from here on
    tripped = next(i for i, s in enumerate(snaps) if s.fault is not None)
    assert 0.19 <= tripped / 500 <= 0.22
    assert "watchdog" in snaps[tripped].fault
    assert snaps[-1].robots["left_arm"].speed_mps < 1e-3
    assert snaps[-1].robots["right_arm"].speed_mps < 1e-3
    # Deceleration, not a jump to zero: speed falls over several ticks.
    speeds = [s.robots["right_arm"].speed_mps for s in snaps[tripped : tripped + 60]]
    assert speeds[10] > 0.2 * speeds[0]
    # Targets again: the fault clears and the arms resume without a jump.
    p = loop.snapshot().robots["left_arm"].actual_position
    snaps = hold(loop, p, 0.2)
    assert snaps[-1].fault is None
    assert max(s.robots["right_arm"].speed_mps for s in snaps) < 0.05


def test_estop_latches_until_reset(make_loop):
    loop, backend = engaged_at_home(make_loop)
    far = np.array(EXP1_LEFT["red"])
    hold(loop, far, 0.3)
    assert loop.snapshot().robots["left_arm"].speed_mps > 0.05
    loop.estop()
    snaps = hold(loop, far, 0.3)  # targets keep coming: nothing moves
    assert all(s.estop and s.fault == "e-stop" and not s.engaged for s in snaps)
    assert snaps[10].robots["left_arm"].speed_mps < 5e-3  # zero at once (the servo: ~10 ms)
    assert snaps[-1].robots["left_arm"].speed_mps < 1e-4
    with pytest.raises(SimError, match="e-stop"):
        loop.engage()
    loop.reset()
    s = loop.run_ticks(1)
    assert not s.estop and s.fault is None and not s.engaged
    loop.engage()
    hold(loop, far, 0.2)
    assert loop.snapshot().engaged
    assert backend.warnings() == {}


def test_engage_makes_no_jump(make_loop, cell):
    loop, _ = make_loop(max_speed_mps=0.25, engage_blend_s=1.0)
    m = mapping.fit("rdiff", cell.primary.keypoint_array(), cell.followers[0].keypoint_array())
    loop.set_follower_map("right_arm", m)
    # Disengaged: the operator moves the target far away; nothing moves.
    far = np.array(EXP1_LEFT["red"])
    snaps = hold(loop, far, 0.5)
    assert all(s.robots["right_arm"].speed_mps < 1e-4 for s in snaps)
    loop.engage()
    snaps = hold(loop, far, 0.3)
    first = [s.robots["right_arm"] for s in snaps[:25]]
    assert max(r.speed_mps for r in first) < 0.05  # the first 50 ms: barely moving
    np.testing.assert_allclose(first[0].target_position, first[0].actual_position, atol=2e-3)
    assert max(s.robots["right_arm"].speed_mps for s in snaps) <= 0.25 * 1.05
    snaps = hold(loop, far, 3.5)
    assert np.linalg.norm(snaps[-1].robots["right_arm"].actual_position - m.position(far)) < 2e-3


def test_map_switch_blends(make_loop):
    loop, _ = engaged_at_home(make_loop, blend_s=1.0, max_speed_mps=1.0)
    hold(loop, HOME, 0.5)
    loop.set_follower_map("right_arm", shift(dy=0.1), map_id="b")
    snaps = hold(loop, HOME, 2.5)
    targets = np.array([s.robots["right_arm"].target_position for s in snaps])
    steps = np.linalg.norm(np.diff(targets, axis=0), axis=1)
    # 0.1 m over 1 s with a minimum-jerk profile: peak 0.1 * 1.875 / 500 per tick.
    assert steps.max() < 0.1 * 1.9 / 500
    np.testing.assert_allclose(targets[ticks(0.5)], HOME + np.array([0, 0.05, 0]), atol=1e-3)
    np.testing.assert_allclose(targets[-1], HOME + np.array([0, 0.1, 0]), atol=1e-9)
    blends = [s.robots["right_arm"].map_blend for s in snaps]
    assert blends[0] < 0.01 and blends[-1] == 1.0
    assert np.linalg.norm(snaps[-1].robots["right_arm"].actual_position - targets[-1]) < 2e-3
    assert snaps[-1].robots["right_arm"].map_id == "b"


@pytest.mark.parametrize(
    "position, wxyz, message",
    [
        ((np.nan, 0.3, 1.1), DOWN, "finite"),
        ((0.6, 0.3, 1.1), (np.nan, 1, 0, 0), "finite"),
        ((0.6, 0.3, 1.1), (0, 2, 0, 0), "unit quaternion"),
        ((0.6, 0.3), DOWN, "shape"),
        ((0.6, 0.3, 2.0), DOWN, "outside the workspace box"),
        ((0.1, 0.3, 1.1), DOWN, "outside the workspace box"),
        ((1.0, -0.2, 0.86), DOWN, "out of reach"),
    ],
)
def test_bad_targets_are_refused(make_loop, position, wxyz, message):
    loop, _ = engaged_at_home(make_loop, engage_blend_s=0.0)
    with pytest.raises(TargetError, match=message):
        loop.set_primary_target(position, wxyz)
    s = loop.run_ticks(5)
    # The previous target stays, nothing reached the IK.
    np.testing.assert_allclose(s.robots["left_arm"].target_position, HOME, atol=1e-12)
    assert np.all(np.isfinite(s.robots["right_arm"].target_position))
    assert s.engaged and s.fault is None


def test_mapped_target_outside_the_box_is_clamped_visibly(make_loop):
    loop, _ = engaged_at_home(make_loop)
    loop.set_follower_map("right_arm", shift(dz=0.5), force=True)
    s = hold(loop, HOME, 1.5)[-1]
    r = s.robots["right_arm"]
    assert r.target_position[2] == pytest.approx(1.45)
    assert "clamped" in r.fault


def test_map_admission(make_loop):
    loop, _ = make_loop(max_gradient=50.0)
    mirror = AffineTestMap(np.diag([1.0, -1.0, 1.0]), np.array([0.0, 0.6, 0.0]))
    with pytest.raises(
        AdmissionError, match=r"folds over the workspace box \(min det J = -1 <= 0\)"
    ):
        loop.set_follower_map("right_arm", mirror)
    with pytest.raises(AdmissionError, match="max gradient"):
        loop.set_follower_map("right_arm", scaled_about(HOME, 60.0))
    loop.set_follower_map("right_arm", scaled_about(HOME, 60.0), map_id="forced", force=True)
    assert loop.run_ticks(1).robots["right_arm"].map_id == "forced"
    # The limit is a bound: a gradient of exactly 50 (50 I: its norm is 50.0 in floats) is in.
    loop.set_follower_map("right_arm", scaled_about(HOME, 50.0), map_id="at_limit")
    assert loop.run_ticks(1).robots["right_arm"].map_id == "at_limit"
    with pytest.raises(SimError, match="primary"):
        loop.set_follower_map("left_arm", shift())
    with pytest.raises(SimError, match="unknown robot"):
        loop.set_follower_map("no_arm", shift())


def test_map_admission_refuses_non_finite_jacobians_by_the_folds_clause_alone(make_loop):
    loop, _ = make_loop()
    box = loop.core.admission_box
    m = NonFiniteBeyond(float(box.lo_m[1] + box.hi_m[1]) / 2, part="jacobian")
    q = mapping.quality(m, box.lo_m, box.hi_m, spacing=loop.config.quality_spacing_m)
    assert q.folds and q.min_det == 1.0 and q.non_finite > 0
    with pytest.raises(
        AdmissionError,
        match=rf"right_arm: it folds .* \(its Jacobian is not finite at {q.non_finite} of "
        rf"{q.n_points} grid points\)",
    ):
        loop.set_follower_map("right_arm", m)
    loop.set_follower_map("right_arm", m, map_id="forced", force=True)
    assert loop.run_ticks(1).robots["right_arm"].map_id == "forced"


def test_map_admission_uses_the_configured_grid_and_names_a_failed_check(make_loop):
    """A spacing too fine for the box is the quality check's error, named as the map's."""
    loop, _ = make_loop(quality_spacing_m=1e-4)
    with pytest.raises(
        AdmissionError, match=r"map for right_arm: quality check failed: spacing: .* exceed"
    ):
        loop.set_follower_map("right_arm", shift())
    assert loop.run_ticks(1).robots["right_arm"].map_id is None


def test_feedforward_removes_the_lag(make_loop):
    errors = {}
    for ff in (True, False):
        loop, _ = engaged_at_home(make_loop, feedforward=ff, max_speed_mps=1.0)
        loop.set_follower_map("right_arm", shift(dx=0.05))
        hold(loop, HOME, 1.5)
        errs = []
        for k in range(ticks(1.0)):
            p = HOME + np.array([0.0, 0.1 * (k + 1) / 500, 0.0])  # 0.1 m/s
            loop.set_primary_target(p, DOWN)
            s = loop.run_ticks(1)
            if k > 250:
                errs.append(s.robots["right_arm"].tracking_error_m)
        errors[ff] = float(np.mean(errs))
    assert errors[False] > 0.03  # v / kp = 5 cm of lag with the P law alone
    assert errors[True] < 0.2 * errors[False]


def test_three_followers():
    arms = (
        arm_at("lead", "primary", (0.0, 0.0, 0.0)),
        arm_at("f1", "follower", (0.0, 0.6, 0.0)),
        arm_at("f2", "follower", (0.0, 1.2, 0.0)),
        arm_at("f3", "follower", (0.0, 1.8, 0.0)),
    )
    cell = CellConfig(arms)
    backend = MujocoBackend(cell, build_model(cell))
    loop = ControlLoop(cell, backend, LoopConfig())
    try:
        loop.set_follower_map("f1", shift(dx=0.05))
        loop.set_follower_map("f2", shift(dy=-0.05))
        loop.set_follower_map("f3", None)
        loop.set_primary_target(HOME, DOWN)
        loop.engage()
        p = HOME + np.array([0.05, 0.05, -0.05])
        s = hold(loop, p, 3.5)[-1]
        dx, dy = np.array([0.05, 0, 0]), np.array([0, 0.05, 0])
        want = {"lead": p, "f1": p + dx, "f2": p - dy, "f3": p}
        for name, w in want.items():
            assert np.linalg.norm(s.robots[name].actual_position - w) < 2e-3, name
        assert s.fault is None
    finally:
        backend.close()


def test_gripper_command_goes_through(make_loop):
    loop, _ = make_loop()
    loop.set_gripper("right_arm", 1.0)
    for _ in range(ticks(1.0)):
        s = loop.run_ticks(1)
    assert s.robots["right_arm"].gripper > 0.9
    assert s.robots["left_arm"].gripper < 0.05
    with pytest.raises(SimError, match="closure"):
        loop.set_gripper("right_arm", 2.0)


def test_thread_runs_at_rate(make_loop):
    loop, _ = make_loop(rate_hz=500.0)
    loop.set_primary_target(HOME, DOWN)
    loop.start()
    try:
        import time

        deadline = time.monotonic() + 10.0
        while loop.snapshot().seq < 400 and time.monotonic() < deadline:
            time.sleep(0.05)
        s = loop.snapshot()
        with pytest.raises(SimError, match="running"):
            loop.run_ticks(1)
    finally:
        loop.stop()
    assert not loop.running
    assert s.seq >= 400
    # Loose bounds: the test machine is shared; the benchmark measures the real numbers.
    assert 50 < s.rate_hz < 550
    assert s.tick_p99_ms > 0
    assert s.running


def test_engage_without_targets_trips_the_watchdog_again(make_loop):
    loop, _ = engaged_at_home(make_loop)
    snaps = [loop.run_ticks(1) for _ in range(ticks(0.3))]
    assert "watchdog" in snaps[-1].fault
    loop.disengage()
    loop.engage()  # clears the fault, but still no targets
    s = loop.run_ticks(5)
    assert s.fault is not None and "watchdog" in s.fault


def test_backend_failure_stops_and_disengages(make_loop):
    loop, backend = engaged_at_home(make_loop)
    backend.close()
    s = loop.run_ticks(1)
    assert s.engaged is False  # a bool in the snapshot (and the API), not just falsy
    assert s.fault.startswith("backend:") and "closed" in s.fault
    assert s.robots["left_arm"].actual_position is None


def test_loop_thread_priority_is_raised_only_for_its_own_thread():
    import os
    import threading
    import time

    from sim import paper_cell

    with pytest.raises(SimError, match="thread_nice"):
        LoopConfig(thread_nice=40)
    cell = paper_cell()
    loop = ControlLoop(cell, MujocoBackend(cell), LoopConfig(thread_nice=-5))
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    allowed = os_allows_nice(-5)
    loop.start()
    try:
        deadline = time.monotonic() + 30
        while loop.priority_raised is None and time.monotonic() < deadline:
            time.sleep(0.01)
        # What the OS allows here, tried independently: raised exactly when it may be.
        assert loop.priority_raised is allowed
        if allowed:
            assert os.getpriority(os.PRIO_PROCESS, loop._thread.native_id) == -5
    finally:
        loop.stop()
    # the calling thread (and so the process's other threads) keep their priority
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before


def test_yield_to_ticks_returns_only_in_the_gaps_between_ticks(make_loop):
    """Cooperative, so judged against a control in the same run: returns of yield_to_ticks
    land in a tick or within clear_s of the next one far less often than plain sleeps of a
    random phase do (a descheduled caller on a loaded machine may land there now and then;
    a yield that does not wait lands there as often as the control)."""
    import time

    loop, _ = make_loop(rate_hz=50.0)  # 20 ms periods: the gaps are easy to see
    loop.set_primary_target(HOME, DOWN)
    t0 = time.perf_counter()
    loop.yield_to_ticks(timeout_s=30.0)  # no thread: at once, whatever the timeout
    assert time.perf_counter() - t0 < 5.0
    spans: list[tuple[float, float]] = []
    original = loop._tick

    def tick(wall_s, dt):
        start = time.perf_counter()
        original(wall_s, dt)
        spans.append((start, time.perf_counter()))

    loop._tick = tick
    rng = np.random.default_rng(0)
    clear_s = 0.008
    loop.start()
    try:
        while len(spans) < 3:
            time.sleep(0.005)
        yielded, control = [], []
        for _ in range(60):
            loop.yield_to_ticks(clear_s=clear_s, timeout_s=0.1)
            yielded.append(time.perf_counter())
            time.sleep(0.003)
        for _ in range(60):
            time.sleep(float(rng.uniform(0.003, 0.023)))
            control.append(time.perf_counter())
        # A clear_s longer than the period is never met: it returns on its timeout.
        t0 = time.perf_counter()
        loop.yield_to_ticks(clear_s=0.05, timeout_s=0.03)
        waited = time.perf_counter() - t0
        # One more tick after the last return, to judge it (waited for, not slept: a loaded
        # machine may hold the loop's thread off for a while).
        last = time.perf_counter()
        while not any(a > last for a, _ in spans) and time.perf_counter() - last < 30.0:
            time.sleep(0.005)
    finally:
        loop.stop()

    def misplaced(returns: list[float]) -> float:
        """Share of the returns (with a later tick to judge them by) inside a tick or less
        than clear_s (minus 3 ms for the caller's wake-up) before the next one."""
        bad = judged = 0
        for r in returns:
            later = [a for a, _ in spans if a > r]
            if not later:
                continue
            judged += 1
            inside = any(a <= r <= b for a, b in spans)
            bad += inside or later[0] - r <= clear_s - 0.003
        assert judged >= 0.8 * len(returns)
        return bad / judged

    bad_yield, bad_control = misplaced(yielded), misplaced(control)
    assert bad_control > 0.15, bad_control  # the control lands in the window ~30 % of the time
    assert bad_yield <= 0.25 * bad_control, (bad_yield, bad_control)
    assert 0.03 <= waited < 5.0
    assert loop.snapshot().rate_hz > 25  # the cooperative waits do not hold the loop back


@pytest.mark.parametrize("spacing", [0.1, None])
def test_an_input_wakes_the_loop_for_a_tick_at_once(make_loop, spacing):
    """At 2 Hz a target set just after a tick is acted on after the spacing (50 ms), not at
    the next slot (500 ms later); without waking it waits for the slot. Each tick advances the
    loop's clock (and the twin) by the time since the tick before, early or not."""
    import threading
    import time

    loop, _ = make_loop(rate_hz=2.0, kp=2.0, wake_min_spacing=spacing)
    ticked = threading.Event()
    snaps = []

    def on_tick(snap):
        snaps.append(snap)
        ticked.set()

    loop.add_listener(on_tick)
    loop.start()
    try:
        waits = []
        for i in range(3):
            ticked.clear()
            assert ticked.wait(5.0)
            t0 = time.perf_counter()
            loop.set_primary_target(HOME + np.array([0.001 * i, 0, 0]), DOWN, seq=100 + i)
            while loop.snapshot().target_seq != 100 + i and time.perf_counter() - t0 < 5.0:
                time.sleep(0.002)
            waits.append(time.perf_counter() - t0)
    finally:
        loop.stop()
    if spacing is None:
        assert min(waits) > 0.3, waits
    else:
        assert max(waits) < 0.3, waits
    # Tick i advances the clock by dt_i = its start - the start of tick i - 1.
    for a, b, c in zip(snaps, snaps[1:], snaps[2:], strict=False):
        assert c.loop_time_s - b.loop_time_s == pytest.approx(b.stamp_s - a.stamp_s, abs=0.01)
