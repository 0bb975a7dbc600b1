"""`ControlLoop`: the paper's manipulator control for every arm of a cell, with safety.

Each tick (default 500 Hz, on its own thread with a steady clock, or stepped with
`run_ticks(n)` faster than real time):

1. read every arm's joint state from the backend; forward kinematics in the IK model;
2. the primary's target comes from the operator (`set_primary_target`); each follower's target
   is `p_hat = Phi(p)`, `q_hat = Psi(p, q)` through its map (blended over `blend_s` after a map
   switch, from where the arm stood over `engage_blend_s` after engaging, clamped to the
   follower's workspace);
3. one mink QP for all arms: `x_dot = kp (x - x_bar)` plus, when enabled, the feed-forward of
   the primary target's velocity (`v` for the primary, `J_Phi(p) v` for each follower);
4. the speed limiter scales every arm's command by one factor (Cartesian and joint limits);
   the watchdog, disengage and e-stop override it;
5. joint velocities go to the backend; `backend.step(dt)` (integrates the twin); a snapshot.

Only the loop's thread touches the backend's physics and the IK model while it runs; other
threads call the setters (which take a lock and copy) and read `snapshot()`.

Time: the loop's own clock (`loop_time_s`) advances by `dt` per tick in `run_ticks`, and by the
time that really passed (at least `dt`, at most 50 ms) on the thread, so the watchdog, blends,
velocity estimates and the twin's physics stay in step with the world even when a tick is late.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.backend import RobotBackend
from sim.config import DOWN_WXYZ, HOME_TCP_M, CellConfig
from sim.errors import AdmissionError, BackendError, SimError, TargetError
from sim.ik import IkSolver
from sim.loop_config import LoopConfig
from sim.poses import (
    mat_to_wxyz,
    norm3,
    quat_conj_wxyz,
    quat_log_wxyz,
    quat_mul_wxyz,
    rotate_wxyz,
    slerp_wxyz,
    transform_point,
)
from sim.safety import (
    SHOULDER_HEIGHT_M,
    SpeedLimiter,
    Workspace,
    check_pose,
    smoothstep,
    smoothstep_rate,
)
from sim.snapshot import LoopSnapshot, RobotSnapshot, frozen_array

# Longest time one late tick may advance the loop's clock and the twin [s].
MAX_CATCH_UP_S = 0.05
# prctl option of linux/prctl.h
_PR_SET_TIMERSLACK = 29


@dataclass
class _Blend:
    """A target moving from a fixed start pose (or an old map) to the live one."""

    t0_s: float
    duration_s: float
    start_p: np.ndarray | None = None
    start_q: np.ndarray | None = None
    old_map: Any = None
    old_map_id: str | None = None

    def weight(self, t_s: float) -> tuple[float, float]:
        """(w, dw/dt) at loop time t_s; w = 1 when done."""
        if self.duration_s <= 0:
            return 1.0, 0.0
        x = (t_s - self.t0_s) / self.duration_s
        return smoothstep(x), smoothstep_rate(x) / self.duration_s


@dataclass
class _Arm:
    name: str
    role: str
    T_world_ws: np.ndarray
    T_ws_world: np.ndarray
    q_world_ws: np.ndarray
    q_ws_world: np.ndarray
    workspace: Workspace
    map: Any = None
    map_id: str | None = None
    map_blend: _Blend | None = None
    engage_blend: _Blend | None = None
    gripper_cmd: float | None = None
    gripper_last: float = float("nan")
    last_cmd: np.ndarray = field(default_factory=lambda: np.zeros(6))
    fault: str | None = None


class _Stats:
    """Tick durations and start times over a window, for rate and percentiles."""

    def __init__(self, window: int) -> None:
        self.durations = np.zeros(window)
        self.starts = np.zeros(window)
        self.n = 0
        self.p50_ms = float("nan")
        self.p99_ms = float("nan")
        self.rate_hz = 0.0

    def add(self, start_s: float, duration_s: float) -> None:
        i = self.n % len(self.durations)
        self.durations[i] = duration_s
        self.starts[i] = start_s
        self.n += 1
        if self.n % 50 == 0 or self.n < 50:
            k = min(self.n, len(self.durations))
            d = self.durations[:k] if self.n <= len(self.durations) else self.durations
            self.p50_ms, self.p99_ms = (float(x) * 1e3 for x in np.percentile(d, [50, 99]))
            if k >= 2:
                starts = self.starts[:k] if self.n <= len(self.starts) else self.starts
                span = float(starts.max() - starts.min())
                self.rate_hz = (k - 1) / span if span > 0 else 0.0

    def reset(self) -> None:
        self.__init__(len(self.durations))  # type: ignore[misc]


class ControlLoop:
    """Drives every arm of `cell` through `backend` (see the module docstring)."""

    def __init__(
        self,
        cell: CellConfig,
        backend: RobotBackend,
        config: LoopConfig | None = None,
        *,
        ik_model: Any = None,
    ) -> None:
        self.cell = cell
        self.backend = backend
        self.config = config if config is not None else LoopConfig()
        cfg = self.config
        self.dt_s = cfg.dt_s
        missing = [a.name for a in cell.arms if a.name not in tuple(backend.robots)]
        if missing:
            raise SimError(f"backend: it does not drive the cell's arms {missing}")
        for arm in cell.arms:
            names = tuple(backend.joint_names(arm.name))
            # A driver may prefix the names ("left_shoulder_pan_joint"); the order must match.
            if len(names) != len(arm.joint_names) or not all(
                n == j or n.endswith(f"_{j}") or n.endswith(f"/{j}")
                for n, j in zip(names, arm.joint_names, strict=True)
            ):
                raise SimError(
                    f"backend: arm {arm.name} has joints {list(names)}, the cell expects "
                    f"{list(arm.joint_names)}"
                )
        self._ik = IkSolver(
            cell,
            kp=cfg.kp,
            dt_s=self.dt_s,
            damping=cfg.ik_damping,
            orientation_cost=cfg.orientation_cost,
            max_joint_speed_rps=cfg.max_joint_speed_rps * cfg.hard_joint_speed_factor,
            model=ik_model,
        )
        self._arms: dict[str, _Arm] = {}
        # Maps are admitted over the primary's box (their domain); each arm clamps to its own.
        self._box = cell.primary.box_or(cfg.workspace_lo_m, cfg.workspace_hi_m)
        for arm in cell.arms:
            box = arm.box_or(cfg.workspace_lo_m, cfg.workspace_hi_m)
            lo, hi = np.array(box.lo_m), np.array(box.hi_m)
            reach = cfg.reach_m if arm.reach_m is None else min(cfg.reach_m, arm.reach_m)
            T_ws_base = arm.T_workspace_base
            height = arm.shoulder_m or SHOULDER_HEIGHT_M
            shoulder = transform_point(T_ws_base, np.array([0.0, 0.0, height]))
            self._arms[arm.name] = _Arm(
                name=arm.name,
                role=arm.role,
                T_world_ws=np.array(arm.T_world_workspace),
                T_ws_world=np.linalg.inv(arm.T_world_workspace),
                q_world_ws=mat_to_wxyz(arm.T_world_workspace[:3, :3]),
                q_ws_world=quat_conj_wxyz(mat_to_wxyz(arm.T_world_workspace[:3, :3])),
                workspace=Workspace(lo=lo, hi=hi, shoulder=shoulder, reach_m=reach),
            )
        self._primary = cell.primary.name
        self._limiter = SpeedLimiter(
            cfg.max_speed_mps, cfg.max_joint_speed_rps, cfg.limiter_release_s
        )
        self._lock = threading.RLock()
        self._stats = _Stats(cfg.stats_window)
        self._thread: threading.Thread | None = None
        #: whether the loop's thread got `config.thread_nice` (None until it starts)
        self.priority_raised: bool | None = None
        self._stop_event = threading.Event()
        self._stepping = threading.Lock()  # one ticker at a time (thread or run_ticks)
        self._listeners: list[Any] = []
        self._old_switch_interval: float | None = None
        self._last_tick_s = 0.0
        # For `yield_to_ticks`: the thread's next tick start (perf_counter), whether a tick
        # runs, and a count of finished ticks to wait on.
        self._next_tick_s = 0.0
        self._ticking = False
        self._ticks_done = 0
        self._tick_cond = threading.Condition(threading.Lock())

        # Operator inputs (under _lock).
        self._target_p: np.ndarray | None = None
        self._target_q: np.ndarray | None = None
        self._target_t = -np.inf
        self._target_v_raw = np.zeros(3)
        self._target_w_raw = np.zeros(3)
        self._target_interval_s = 0.0
        self._target_stamp = -np.inf
        self._target_source: str | None = None
        self._target_wall_s = float("nan")
        self._ref_p = np.zeros(3)
        self._ref_q = np.array([1.0, 0.0, 0.0, 0.0])
        self._engaged = False
        self._estop = False
        self._fault: str | None = None
        self._engage_request = False
        self._feedforward = cfg.feedforward

        # Loop-thread state.
        self._t = 0.0
        self._seq = 0
        self._v_ff = np.zeros(3)
        self._w_ff = np.zeros(3)
        self._stopping_t0: float | None = None
        self._stop_cmd: dict[str, np.ndarray] = {}
        self._watchdog_tripped = False
        self._deadline_misses = 0
        self._snapshot = self._initial_snapshot()

    # ---------------------------------------------------------------- operator inputs
    def set_primary_target(self, position: Any, wxyz: Any, *, source: str | None = None) -> None:
        """The operator's target for the primary, in its workspace frame: position (3,) [m],
        wxyz (4,); source: who sent it (shown in snapshots, e.g. "api", "ui"). Raises
        TargetError for non-finite, non-unit, out-of-box or out-of-reach poses (the previous
        target stays)."""
        # In a gap between ticks (see yield_to_ticks): targets stream in from other threads
        # (REST, the UI, a device) and must not hold the GIL when a tick is due.
        self.yield_to_ticks(clear_s=0.3e-3)
        p, q = check_pose(position, wxyz)
        arm = self._arms[self._primary]
        why = arm.workspace.violation(p, q)
        if why is not None:
            raise TargetError(f"target: {self._primary} {why}")
        # The velocity estimate needs the true spacing of the targets: the wall clock while the
        # thread runs (ticks may be late), the loop's clock when stepped with run_ticks.
        stamp = time.perf_counter() if self.running else self._t
        with self._lock:
            if self._target_p is None:
                self._target_v_raw = np.zeros(3)
                self._target_w_raw = np.zeros(3)
                self._ref_p, self._ref_q, self._target_stamp = p, q, stamp
            elif stamp - self._target_stamp >= 0.5 * self.dt_s:
                # Differences over less than half a tick (a burst of targets after a stall)
                # would turn timing noise into huge velocities: wait for a longer baseline.
                interval = stamp - self._target_stamp
                v = (p - self._ref_p) / interval
                w = quat_log_wxyz(quat_mul_wxyz(q, quat_conj_wxyz(self._ref_q))) / interval
                # A feed-forward is a hint, never a reason to move fast: bound it.
                cap = 4.0 * self.config.max_speed_mps
                n = norm3(v)
                self._target_v_raw = v if n <= cap else v * (cap / n)
                self._target_w_raw = w
                self._target_interval_s = interval
                self._ref_p, self._ref_q, self._target_stamp = p, q, stamp
            self._target_p, self._target_q = p, q
            self._target_t = self._t
            self._target_source, self._target_wall_s = source, time.time()

    def engage(self) -> None:
        """Engage the clutch: every arm starts from where it is and blends to its target."""
        with self._lock:
            if self._estop:
                raise SimError("engage: the e-stop is latched; reset() first")
            self._engage_request = True
            self._engaged = True
            self._fault = None

    def disengage(self) -> None:
        """Release the clutch: every arm decelerates to a stop; targets may move freely."""
        with self._lock:
            self._engaged = False
            self._engage_request = False

    def estop(self) -> None:
        """Zero velocity at once on every arm; latched until `reset()`."""
        with self._lock:
            self._estop = True
            self._engaged = False
            self._engage_request = False
            self._fault = "e-stop"
        for robot in self._arms:
            # Best effort: the loop keeps commanding zero; the fault is already latched.
            with contextlib.suppress(BackendError):
                self.backend.send_joint_velocities(robot, np.zeros(6))

    def reset(self) -> None:
        """Clear the e-stop and faults; the loop stays disengaged."""
        with self._lock:
            self._estop = False
            self._engaged = False
            self._engage_request = False
            self._fault = None
            for arm in self._arms.values():
                arm.fault = None

    def set_feedforward(self, enabled: bool) -> None:
        """Switch the velocity feed-forward on or off (takes effect next tick)."""
        with self._lock:
            self._feedforward = bool(enabled)

    def set_follower_map(
        self, robot: str, map: Any, *, map_id: str | None = None, force: bool = False
    ) -> None:
        """Make `map` (a `mapping.Map` from the primary's workspace to `robot`'s; None: the
        identity) the follower's active map, blending over `blend_s`.

        Admission: over the workspace box, a map that folds (`min_det <= 0`) or whose max
        gradient exceeds `max_gradient` raises AdmissionError unless `force`.
        """
        arm = self._arms.get(robot)
        if arm is None:
            raise SimError(f"robot: unknown robot {robot!r}; the cell has {list(self._arms)}")
        if arm.role != "follower":
            raise SimError(f"robot: {robot} is the primary; maps are set on followers")
        if map is not None:
            for attr in ("position", "orientation", "jacobian"):
                if not callable(getattr(map, attr, None)):
                    raise SimError(f"map: has no {attr}() method (not a mapping.Map?)")
            if not force:
                self._admit(robot, map)
            # Evaluate once here, on the caller's thread: a map whose first call compiles
            # kernels (or fails) must not stall or fault the loop's thread.
            with self._lock:
                probe = self._target_p, self._target_q
            p = (
                probe[0]
                if probe[0] is not None
                else self._arms[self._primary].workspace.clamp(
                    np.array(HOME_TCP_M), np.array(DOWN_WXYZ)
                )
            )
            q = probe[1] if probe[1] is not None else np.array(DOWN_WXYZ)
            try:
                _apply_map(map, p, q)
            except Exception as exc:
                raise SimError(f"map for {robot}: evaluating it failed: {exc}") from exc
        with self._lock:
            if self._engaged and self.config.blend_s > 0 and (map is not arm.map):
                arm.map_blend = _Blend(
                    t0_s=self._t,
                    duration_s=self.config.blend_s,
                    old_map=self._effective_old_map(arm),
                    old_map_id=arm.map_id,
                )
            else:
                arm.map_blend = None
            arm.map = map
            arm.map_id = map_id

    def _effective_old_map(self, arm: _Arm) -> Any:
        # A switch during a blend restarts from the map being blended to (a small step of at
        # most the remaining blend; acceptable, and the speed limiter bounds it).
        return arm.map

    def _admit(self, robot: str, map: Any) -> None:
        # Submodules, not the package: works even where `mapping` resolves as a namespace.
        from mapping.errors import MappingError
        from mapping.quality import quality

        cfg = self.config
        try:
            q = quality(map, self._box.lo_m, self._box.hi_m, spacing=cfg.quality_spacing_m)
        except MappingError as exc:
            raise AdmissionError(f"map for {robot}: quality check failed: {exc}") from exc
        if q.min_det <= 0 or getattr(q, "folds", False):
            raise AdmissionError(
                f"map for {robot}: it folds over the workspace box (min det J = {q.min_det:.3g} "
                "<= 0); pass force=True to use it anyway"
            )
        if q.max_gradient > cfg.max_gradient:
            raise AdmissionError(
                f"map for {robot}: max gradient {q.max_gradient:.3g} over the workspace box "
                f"exceeds the limit {cfg.max_gradient:.3g}; pass force=True to use it anyway"
            )

    def set_gripper(self, robot: str, closure: float) -> None:
        """Gripper command for `robot`: closure in [0, 1] (0 open, 1 closed)."""
        if robot not in self._arms:
            raise SimError(f"robot: unknown robot {robot!r}; the cell has {list(self._arms)}")
        try:
            c = float(closure)
        except (TypeError, ValueError):
            raise SimError(f"closure: must be a number in [0, 1], got {closure!r}") from None
        if not 0.0 <= c <= 1.0:
            raise SimError(f"closure: must lie in [0, 1], got {closure!r}")
        with self._lock:
            self._arms[robot].gripper_cmd = c
            self._arms[robot].gripper_last = c

    def add_listener(self, callback: Any) -> None:
        """Call `callback(snapshot)` on the loop's thread after every tick (keep it short)."""
        with self._lock:
            self._listeners.append(callback)

    def remove_listener(self, callback: Any) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    # ---------------------------------------------------------------- running
    def start(self) -> None:
        """Run the loop on its own thread at `rate_hz` (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_event.clear()
        if self.config.switch_interval_s is not None:
            self._old_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(min(self._old_switch_interval, self.config.switch_interval_s))
        self._thread = threading.Thread(target=self._run, name="replica-control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread; every arm is sent zero velocity (idempotent)."""
        self._stop_event.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                raise SimError(f"loop: the thread did not stop within {timeout_s} s")
        self._thread = None
        if self._old_switch_interval is not None:
            sys.setswitchinterval(self._old_switch_interval)
            self._old_switch_interval = None
        for robot in self._arms:
            with contextlib.suppress(BackendError):
                self.backend.send_joint_velocities(robot, np.zeros(6))

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def run_ticks(self, n: int) -> LoopSnapshot:
        """Run n ticks back to back on the caller's thread (faster than real time; the loop's
        clock still advances dt per tick). Not while the thread runs."""
        if self.running:
            raise SimError("run_ticks: the loop's thread is running; stop() it first")
        if int(n) < 0:
            raise SimError(f"n: must be >= 0, got {n}")
        for _ in range(int(n)):
            self._tick_timed(deadline_s=None, dt_s=self.dt_s)
        return self._snapshot

    def snapshot(self) -> LoopSnapshot:
        """The latest state (immutable; cheap; any thread)."""
        return self._snapshot

    def yield_to_ticks(self, clear_s: float = 0.6e-3, timeout_s: float = 0.01) -> None:
        """Return once the loop's thread is neither ticking nor due within clear_s [s] (after
        at most timeout_s [s]; at once when the thread does not run or on the thread itself).

        Cooperative scheduling for other threads of this process that run long stretches of
        Python (the UI's posing): called between their pieces of work, they never hold the
        GIL when a tick is due. Taking the GIL from a busy thread costs the loop's thread
        ~0.7 ms typical and over 2 ms at p99 on a 2-core machine, whatever the switch
        interval; this costs the caller at most one tick.
        """
        thread = self._thread
        if thread is None or thread is threading.current_thread() or not thread.is_alive():
            return
        end = time.perf_counter() + timeout_s
        with self._tick_cond:
            while True:
                now = time.perf_counter()
                if now >= end:
                    return
                if not self._ticking and self._next_tick_s - now > clear_s:
                    return
                done = self._ticks_done
                # Until the tick that runs or is due has finished.
                self._tick_cond.wait_for(
                    lambda done=done: self._ticks_done != done or not self.running,
                    timeout=end - now,
                )

    def _raise_priority(self) -> None:
        nice = self.config.thread_nice
        if nice is None:
            return
        try:
            # On Linux a thread is a schedulable task: this touches only the loop's thread.
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
            self.priority_raised = True
        except (PermissionError, OSError, AttributeError):
            self.priority_raised = False

    @staticmethod
    def _tighten_timer_slack() -> None:
        # Linux lets a sleeping thread wake up to 50 us late by default (timer slack); this
        # thread's sleeps end at its deadlines. Per thread; harmless where unavailable.
        if sys.platform.startswith("linux"):
            with contextlib.suppress(OSError, AttributeError):
                ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)

    def _run(self) -> None:
        self._raise_priority()
        self._tighten_timer_slack()
        period = self.dt_s
        next_t = time.perf_counter()
        prev_start: float | None = None
        while not self._stop_event.is_set():
            next_t += period
            with self._tick_cond:
                self._ticking = True
            start = time.perf_counter()
            # The world does not wait for a late tick: advance the clock (and the twin) by the
            # time that really passed (bounded: kp * dt stays far below 1).
            elapsed = period if prev_start is None else start - prev_start
            prev_start = start
            dt_s = min(max(elapsed, period), max(4 * period, MAX_CATCH_UP_S))
            try:
                self._tick_timed(deadline_s=next_t, dt_s=dt_s)
            finally:
                now = time.perf_counter()
                if now > next_t + period:
                    # Far behind (e.g. the process was descheduled): skip the lost slots
                    # rather than running a burst of ticks.
                    next_t = now
                with self._tick_cond:
                    self._ticking = False
                    self._next_tick_s = next_t
                    self._ticks_done += 1
                    self._tick_cond.notify_all()
            delay = next_t - now
            if delay > 0:
                time.sleep(delay)

    def _tick_timed(self, deadline_s: float | None, dt_s: float | None = None) -> None:
        with self._stepping:
            start = time.perf_counter()
            self._tick(start, self.dt_s if dt_s is None else dt_s)
            end = time.perf_counter()
            if deadline_s is not None and end > deadline_s:
                self._deadline_misses += 1
            self._stats.add(start, end - start)
            self._last_tick_s = end - start

    # ---------------------------------------------------------------- one tick
    def _tick(self, wall_s: float, dt: float) -> None:
        cfg = self.config
        with self._lock:
            estop = self._estop
            engaged = self._engaged
            engage_request = self._engage_request
            self._engage_request = False
            target_p = self._target_p
            target_q = self._target_q
            target_age = self._t - self._target_t
            v_raw, w_raw = self._target_v_raw, self._target_w_raw
            interval = self._target_interval_s
            feedforward = self._feedforward
            grip = {n: a.gripper_cmd for n, a in self._arms.items()}
            for a in self._arms.values():
                a.gripper_cmd = None
            listeners = list(self._listeners)

        # 1. state
        states = {}
        try:
            for robot in self._arms:
                states[robot] = self.backend.read_state(robot)
            self._ik.set_joint_positions({r: s.positions for r, s in states.items()})
        except (BackendError, SimError) as exc:
            self._on_fault(f"backend: {exc}")
            self._publish(wall_s, states, {}, {}, 1.0, None, listeners)
            self._advance(dt)
            return
        with self._lock:
            if self._fault is not None and self._fault.startswith("backend:"):
                # The arms answer again: say so, but stay disengaged until engage().
                self._fault = "e-stop" if self._estop else None
        actual: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for robot, arm in self._arms.items():
            p_w, q_w = self._ik.tcp_pose(robot)
            actual[robot] = (
                transform_point(arm.T_ws_world, p_w),
                rotate_wxyz(arm.q_ws_world, q_w),
            )

        # Feed-forward velocity estimate of the primary target (filtered, zero when stale).
        stale = target_age > max(3.0 * interval, 0.05) or target_p is None
        v_in = np.zeros(3) if stale else v_raw
        w_in = np.zeros(3) if stale else w_raw
        alpha = 1.0 if cfg.feedforward_filter_s <= 0 else min(1.0, dt / cfg.feedforward_filter_s)
        self._v_ff = self._v_ff + alpha * (v_in - self._v_ff)
        self._w_ff = self._w_ff + alpha * (w_in - self._w_ff)

        targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        commands: dict[str, np.ndarray] = {}
        scale, limited_by = 1.0, None
        tracking = engaged and not estop and target_p is not None
        if engaged and target_p is None:
            # Engaged before any target: hold the primary where it is.
            with self._lock:
                self._target_p, self._target_q = actual[self._primary]
                self._target_t = self._t
            target_p, target_q = actual[self._primary]
            tracking, target_age = True, 0.0
        if tracking and target_age > cfg.watchdog_timeout_s:
            self._watchdog_tripped = True
            with self._lock:
                if self._fault is None:  # also after an engage() that cleared an older trip
                    self._fault = (
                        f"watchdog: no primary target for {target_age:.3f} s "
                        f"(timeout {cfg.watchdog_timeout_s} s); arms stopped"
                    )
            tracking = False
        elif tracking and self._watchdog_tripped:
            # Targets are back: resume from where the arms stopped, without a jump.
            self._watchdog_tripped = False
            with self._lock:
                if self._fault is not None and self._fault.startswith("watchdog"):
                    self._fault = None
            engage_request = True

        if estop:
            commands = {r: np.zeros(6) for r in self._arms}
            self._stopping_t0 = None
            self._limiter.reset()
        elif tracking:
            self._stopping_t0 = None
            if engage_request:
                for robot, arm in self._arms.items():
                    arm.engage_blend = _Blend(
                        t0_s=self._t,
                        duration_s=cfg.engage_blend_s,
                        start_p=actual[robot][0].copy(),
                        start_q=actual[robot][1].copy(),
                    )
                    arm.last_cmd = np.zeros(6)
                self._limiter.reset()
            try:
                targets, ff = self._targets(target_p, target_q, feedforward)
                world_t, world_ff = {}, {}
                for robot, (p, q) in targets.items():
                    arm = self._arms[robot]
                    world_t[robot] = (
                        transform_point(arm.T_world_ws, p),
                        rotate_wxyz(arm.q_world_ws, q),
                    )
                    if robot in ff:
                        R = arm.T_world_ws[:3, :3]
                        world_ff[robot] = (R @ ff[robot][0], R @ ff[robot][1])
                result = self._ik.solve(world_t, world_ff if world_ff else None)
            except Exception as exc:
                self._on_fault(f"control: {type(exc).__name__}: {exc}")
                self._publish(wall_s, states, actual, {}, 1.0, None, listeners)
                self._advance(dt)
                return
            speeds = {r: norm3(v) for r, v in result.tcp_velocity.items()}
            joint = {r: float(np.abs(v).max()) for r, v in result.velocities.items()}
            scale, limited_by = self._limiter.update(speeds, joint, dt)
            commands = {r: v * scale for r, v in result.velocities.items()}
        else:
            # Disengaged or watchdog: ramp the last command down to zero.
            if self._stopping_t0 is None:
                self._stopping_t0 = self._t
                self._stop_cmd = {r: a.last_cmd.copy() for r, a in self._arms.items()}
            k = max(0.0, 1.0 - (self._t - self._stopping_t0) / cfg.stop_decel_s)
            commands = {r: self._stop_cmd.get(r, np.zeros(6)) * k for r in self._arms}
            self._limiter.reset()
            for arm in self._arms.values():
                arm.engage_blend = None

        try:
            for robot, cmd in commands.items():
                self.backend.send_joint_velocities(robot, cmd)
                self._arms[robot].last_cmd = cmd
            for robot, c in grip.items():
                if c is not None:
                    self.backend.send_gripper(robot, c)
            self.backend.step(dt)
        except (BackendError, SimError) as exc:
            self._on_fault(f"backend: {exc}")
        if not tracking and target_p is not None:
            # Not driving the arms: still show where each target is (the operator may be
            # repositioning), without blends or feed-forward.
            for arm in self._arms.values():
                arm.engage_blend = None
            try:
                targets, _ = self._targets(target_p, target_q, False)
            except Exception:  # display only; the arms are not driven
                targets = {}
        self._publish(
            wall_s, states, actual, targets, scale, limited_by, listeners, commands, tracking
        )
        self._advance(dt)

    def _advance(self, dt: float) -> None:
        self._seq += 1
        self._t += dt

    def _on_fault(self, message: str) -> None:
        with self._lock:
            if not self._estop:  # a latched e-stop stays the headline
                self._fault = message
            self._engaged = False
            self._engage_request = False
        for robot, arm in self._arms.items():
            arm.last_cmd = np.zeros(6)
            with contextlib.suppress(BackendError):
                self.backend.send_joint_velocities(robot, np.zeros(6))

    def _targets(
        self, p: np.ndarray, q: np.ndarray, feedforward: bool
    ) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Each arm's target and feed-forward velocity, in its workspace frame."""
        t = self._t
        v, w = self._v_ff, self._w_ff
        targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        ff: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for robot, arm in self._arms.items():
            arm.fault = None
            if arm.role == "primary":
                tp, tq, tv = p, q, v
            else:
                tp, tq, J = _apply_map(arm.map, p, q)
                tv = J @ v
                blend = arm.map_blend
                if blend is not None:
                    wgt, rate = blend.weight(t)
                    if wgt >= 1.0:
                        arm.map_blend = None
                    else:
                        op, oq, oJ = _apply_map(blend.old_map, p, q)
                        tv = (1 - wgt) * (oJ @ v) + wgt * tv + rate * (tp - op)
                        tp = (1 - wgt) * op + wgt * tp
                        tq = slerp_wxyz(oq, tq, wgt)
                why = arm.workspace.violation(tp, tq)
                if why is not None:
                    tp = arm.workspace.clamp(tp, tq)
                    tv = np.zeros(3)
                    arm.fault = f"mapped target clamped: {why}"
            tw = w
            eb = arm.engage_blend
            if eb is not None:
                wgt, rate = eb.weight(t)
                if wgt >= 1.0:
                    arm.engage_blend = None
                else:
                    tv = wgt * tv + rate * (tp - eb.start_p)
                    tw = wgt * w
                    tp = (1 - wgt) * eb.start_p + wgt * tp
                    tq = slerp_wxyz(eb.start_q, tq, wgt)
            targets[robot] = (tp, tq)
            if feedforward:
                ff[robot] = (tv, tw)
        return targets, ff

    # ---------------------------------------------------------------- snapshots
    def _initial_snapshot(self) -> LoopSnapshot:
        robots = {}
        for robot, arm in self._arms.items():
            robots[robot] = RobotSnapshot(
                role=arm.role,
                map_id=arm.map_id,
                target_position=None,
                target_wxyz=None,
                actual_position=None,
                actual_wxyz=None,
                joint_positions=None,
                speed_mps=0.0,
                limited=False,
                tracking_error_m=None,
            )
        return LoopSnapshot(
            engaged=False,
            estop=False,
            fault=None,
            rate_hz=0.0,
            tick_p99_ms=0.0,
            deadline_misses=0,
            stamp_s=time.monotonic(),
            seq=0,
            robots=robots,
            feedforward=self._feedforward,
        )

    def _publish(
        self,
        wall_s: float,
        states: Mapping[str, Any],
        actual: Mapping[str, tuple[np.ndarray, np.ndarray]],
        targets: Mapping[str, tuple[np.ndarray, np.ndarray]],
        scale: float,
        limited_by: str | None,
        listeners: list[Any],
        commands: Mapping[str, np.ndarray] | None = None,
        tracking: bool = False,
    ) -> None:
        robots: dict[str, RobotSnapshot] = {}
        for robot, arm in self._arms.items():
            st = states.get(robot)
            target = targets.get(robot)
            act = actual.get(robot)
            speed = 0.0
            commanded = 0.0
            if st is not None and act is not None:
                J = self._ik.tcp_linear_jacobian(robot)
                speed = norm3(J @ st.velocities)
                if commands is not None and robot in commands:
                    commanded = norm3(J @ commands[robot])
            err = None
            if target is not None and act is not None:
                err = norm3(target[0] - act[0])
            robots[robot] = RobotSnapshot(
                role=arm.role,
                map_id=arm.map_id,
                target_position=None if target is None else frozen_array(target[0]),
                target_wxyz=None if target is None else frozen_array(target[1]),
                actual_position=None if act is None else frozen_array(act[0]),
                actual_wxyz=None if act is None else frozen_array(act[1]),
                joint_positions=None if st is None else frozen_array(st.positions),
                speed_mps=speed,
                limited=scale < 1.0,
                tracking_error_m=err,
                fault=arm.fault,
                commanded_mps=commanded,
                gripper=float(st.gripper) if st is not None else float("nan"),
                map_blend=1.0 if arm.map_blend is None else arm.map_blend.weight(self._t)[0],
                tracking=bool(tracking),
                joint_velocities=None if st is None else frozen_array(st.velocities),
                command_velocities=None
                if commands is None or robot not in commands
                else frozen_array(commands[robot]),
                gripper_command=arm.gripper_last,
            )
        with self._lock:
            engaged, estop, fault = self._engaged, self._estop, self._fault
            feedforward = self._feedforward
            op_p, op_q = self._target_p, self._target_q
            op_source, op_stamp = self._target_source, self._target_wall_s
        snap = LoopSnapshot(
            engaged=engaged,
            estop=estop,
            fault=fault,
            rate_hz=self._stats.rate_hz,
            tick_p99_ms=self._stats.p99_ms if self._stats.n else 0.0,
            deadline_misses=self._deadline_misses,
            stamp_s=time.monotonic(),
            seq=self._seq + 1,
            robots=robots,
            loop_time_s=self._t,
            speed_scale=scale,
            limited_by=limited_by,
            tick_p50_ms=self._stats.p50_ms if self._stats.n else 0.0,
            last_tick_ms=self._last_tick_s * 1e3,
            running=self.running,
            feedforward=feedforward,
            operator_position=None if op_p is None else frozen_array(op_p),
            operator_wxyz=None if op_q is None else frozen_array(op_q),
            operator_source=op_source,
            operator_stamp_s=op_stamp,
        )
        self._snapshot = snap
        for callback in listeners:
            try:
                callback(snap)
            except Exception:
                with self._lock:
                    if callback in self._listeners:
                        self._listeners.remove(callback)


def _apply_map(map: Any, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p_hat (3,), q_hat (4,), J (3, 3)) of a map (None: identity)."""
    if map is None:
        return p, q, np.eye(3)
    if hasattr(map, "pose"):
        tp, tq = map.pose(p, q)
    else:
        tp, tq = map.position(p), map.orientation(p, q)
    tp = np.asarray(tp, dtype=float).reshape(3)
    tq = np.asarray(tq, dtype=float).reshape(4)
    J = np.asarray(map.jacobian(p), dtype=float).reshape(3, 3)
    if not (np.isfinite(tp).all() and np.isfinite(tq).all() and np.isfinite(J).all()):
        raise TargetError("map: returned a non-finite pose or Jacobian")
    return tp, tq / norm3(tq), J
