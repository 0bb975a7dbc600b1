"""`ControlLoop`: the in-process runner of the controller (`sim.core.ControlCore`).

The core decides what the arms do, one pure step at a time; this runner owns what a step must
not: the thread and its steady clock (default 500 Hz), OS tuning (nice value, timer slack,
SCHED_FIFO where the process may), the robot backend's I/O, the statistics (rate, tick time
percentiles, deadline misses) and the thread-safe setters other threads call. Setters queue
their input under a lock; the next tick hands everything queued to `core.step` at once.

Each tick: read every arm's joint state from the backend; `core.step(inputs, states, dt)`;
send the joint velocities and gripper commands; `backend.step(dt)` (integrates a twin); publish
the snapshot and call the listeners.

Schedule: a tick every period, and one at once when a target or command comes in (after at
least `config.wake_min_spacing` of a period since the last tick; the schedule runs on from
there), so an input waits for the tick's own work, not for the next slot.

Time: the loop's own clock (`loop_time_s`) advances by `dt` per tick in `run_ticks`, and by the
time that really passed on the thread (at least `dt` on schedule, the time since the last tick
for a woken one, at most 50 ms), so the watchdog, blends, velocity estimates and the twin's
physics stay in step with the world even when a tick is late.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import sys
import threading
import time
from typing import Any

import numpy as np

from sim.backend import RobotBackend
from sim.config import DOWN_WXYZ, HOME_TCP_M, CellConfig
from sim.core import (
    Command,
    ControlCore,
    MapInput,
    StepInputs,
    TargetInput,
    Timing,
    apply_map,
)
from sim.errors import AdmissionError, BackendError, SimError
from sim.faults import Fault
from sim.loop_config import LoopConfig
from sim.snapshot import LoopSnapshot
from sim.thread_priority import raise_thread_priority

# Longest time one late tick may advance the loop's clock and the twin [s].
MAX_CATCH_UP_S = 0.05
# prctl option of linux/prctl.h
_PR_SET_TIMERSLACK = 29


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
    """Runs a `ControlCore` for `arms` (default: all) of `cell` through `backend`."""

    def __init__(
        self,
        cell: CellConfig,
        backend: RobotBackend,
        config: LoopConfig | None = None,
        *,
        ik_model: Any = None,
        arms: tuple[str, ...] | None = None,
    ) -> None:
        self.cell = cell
        self.backend = backend
        self.config = config if config is not None else LoopConfig()
        self.dt_s = self.config.dt_s
        names = cell.names if arms is None else tuple(arms)
        missing = [n for n in names if n not in tuple(backend.robots)]
        if missing:
            raise SimError(f"backend: it does not drive the cell's arms {missing}")
        for name in names:
            arm = cell.arm(name)
            got = tuple(backend.joint_names(name))
            # A driver may prefix the names ("left_shoulder_pan_joint"); the order must match.
            if len(got) != len(arm.joint_names) or not all(
                n == j or n.endswith(f"_{j}") or n.endswith(f"/{j}")
                for n, j in zip(got, arm.joint_names, strict=True)
            ):
                raise SimError(
                    f"backend: arm {name} has joints {list(got)}, the cell expects "
                    f"{list(arm.joint_names)}"
                )
        self.core = ControlCore(cell, self.config, arms=names, ik_model=ik_model)
        self._names = names
        self._lock = threading.RLock()
        self._stats = _Stats(self.config.stats_window)
        self._thread: threading.Thread | None = None
        #: whether the loop's thread got `config.thread_nice` (None until it starts)
        self.priority_raised: bool | None = None
        #: whether the loop's thread got SCHED_FIFO (None: not asked or not started)
        self.sched_fifo: bool | None = None
        self._stop_event = threading.Event()
        self._wake = threading.Event()  # an input came in: tick now (see _run)
        self._stepping = threading.Lock()  # one ticker at a time (thread or run_ticks)
        self._listeners: list[Any] = []
        self._old_switch_interval: float | None = None
        self._last_tick_s = 0.0
        self._deadline_misses = 0
        # For `yield_to_ticks`: the thread's next tick start (perf_counter), whether a tick
        # runs, and a count of finished ticks to wait on.
        self._next_tick_s = 0.0
        self._ticking = False
        self._ticks_done = 0
        self._tick_cond = threading.Condition(threading.Lock())
        # Inputs queued for the next tick (under _lock).
        self._commands: list[Command] = []
        self._maps: list[MapInput] = []
        self._target: TargetInput | None = None
        self._gripper: dict[str, float] = {}
        self._feedforward: bool | None = None
        self._fault: tuple[Fault, str] | None = None
        self._target_seq = 0
        #: input batches handed to the core so far, and the one behind the latest snapshot
        self.inputs_taken = 0
        self.published_take = 0
        #: the last tick's compute time per part [s]: the runner's (read, send, backend_step:
        #: the backend's I/O and a twin's physics; step: all of `core.step`; tick: from the
        #: read to the end of backend_step, listeners not included) and the core's
        #: `StepOutput.parts_s` (see `sim.core.STEP_PARTS`). Listeners read it on the loop's
        #: thread (a profiler); it is replaced, never mutated.
        self.last_parts_s: dict[str, float] = {}
        self._snapshot = self.core.initial_snapshot(time.monotonic())

    @property
    def arm_names(self) -> tuple[str, ...]:
        """The arms this loop drives."""
        return self._names

    # ---------------------------------------------------------------- operator inputs
    def set_primary_target(
        self,
        position: Any,
        wxyz: Any,
        *,
        seq: int | None = None,
        stamp_s: float = math.nan,
        source: str | None = None,
        cooperative: bool = True,
    ) -> None:
        """The operator's target for the primary, in its workspace frame: position (3,) [m],
        wxyz (4,); seq: the sender's sequence number (default: counted here); stamp_s: the
        sender's `time.time()` when it made the target; source: who sent it (shown in
        snapshots, e.g. "api", "ui"); cooperative: wait for a gap between ticks first (see
        `yield_to_ticks`; False for a caller that runs only this, e.g. a Zenoh callback).
        Raises TargetError for non-finite, non-unit, out-of-box or out-of-reach poses (the
        previous target stays)."""
        # The velocity estimate needs the true spacing of the targets: the wall clock while the
        # thread runs (ticks may be late), the loop's clock when stepped with run_ticks.
        received = time.perf_counter() if self.running else self.core.loop_time_s
        # In a gap between ticks (see yield_to_ticks): targets stream in from other threads
        # (REST, the UI, a device) and must not hold the GIL when a tick is due.
        if cooperative:
            self.yield_to_ticks(clear_s=0.3e-3)
        p, q = self.core.check_target(position, wxyz)
        with self._lock:
            self._target_seq = self._target_seq + 1 if seq is None else int(seq)
            self._target = TargetInput(
                p, q, self._target_seq, float(stamp_s), received, source, time.time()
            )
        self._wake.set()

    def engage(self) -> None:
        """Engage the clutch: every arm starts from where it is and blends to its target."""
        with self._lock:
            if self._estop_pending():
                raise SimError("engage: the e-stop is latched; reset() first")
            self._commands.append(Command.ENGAGE)
        self._wake.set()

    def disengage(self) -> None:
        """Release the clutch: every arm decelerates to a stop; targets may move freely."""
        with self._lock:
            self._commands.append(Command.DISENGAGE)
        self._wake.set()

    def estop(self) -> None:
        """Zero velocity at once on every arm; latched until `reset()`."""
        with self._lock:
            self._commands.append(Command.ESTOP)
        self._send_zeros()
        self._wake.set()

    def reset(self) -> None:
        """Clear the e-stop and faults; the loop stays disengaged."""
        with self._lock:
            self._commands.append(Command.RESET)
            self._fault = None
        self._wake.set()

    def set_feedforward(self, enabled: bool) -> None:
        """Switch the velocity feed-forward on or off (takes effect next tick)."""
        with self._lock:
            self._feedforward = bool(enabled)

    def set_follower_map(
        self, robot: str, map: Any, *, map_id: Any = None, force: bool = False
    ) -> None:
        """Make `map` (a `mapping.Map` from the primary's workspace to `robot`'s; None: the
        identity) the follower's active map, blending over `blend_s`.

        Admission: over the workspace box, a map that folds (`min_det <= 0`) or whose max
        gradient exceeds `max_gradient` raises AdmissionError unless `force`.
        """
        role = self.core.role(robot)
        if role is None:
            raise SimError(f"robot: unknown robot {robot!r}; the loop has {list(self._names)}")
        if role != "follower":
            raise SimError(f"robot: {robot} is the primary; maps are set on followers")
        if map is not None:
            for attr in ("position", "orientation", "jacobian"):
                if not callable(getattr(map, attr, None)):
                    raise SimError(f"map: has no {attr}() method (not a mapping.Map?)")
            if not force:
                self._admit(robot, map)
            # Evaluate once here, on the caller's thread: a map whose first call compiles
            # kernels (or fails) must not stall or fault the loop's thread.
            probe = self.core.target()
            if probe is None:
                down = np.array(DOWN_WXYZ)
                probe = (self.core.clamp_to_primary_box(np.array(HOME_TCP_M), down), down)
            try:
                apply_map(map, probe[0], probe[1])
            except Exception as exc:
                raise SimError(f"map for {robot}: evaluating it failed: {exc}") from exc
        with self._lock:
            self._maps.append(MapInput(robot, map, map_id))

    def _admit(self, robot: str, map: Any) -> None:
        # Submodules, not the package: works even where `mapping` resolves as a namespace.
        from mapping.errors import MappingError
        from mapping.quality import quality

        cfg = self.config
        try:
            box = self.core.admission_box
            q = quality(map, box.lo_m, box.hi_m, spacing=cfg.quality_spacing_m)
        except MappingError as exc:
            raise AdmissionError(f"map for {robot}: quality check failed: {exc}") from exc
        if q.min_det <= 0 or q.folds:
            why = (
                f"its Jacobian is not finite at {q.non_finite} of {q.n_points} grid points"
                if q.non_finite
                else f"min det J = {q.min_det:.3g} <= 0"
            )
            raise AdmissionError(
                f"map for {robot}: it folds over the workspace box ({why}); "
                "pass force=True to use it anyway"
            )
        if q.max_gradient > cfg.max_gradient:
            raise AdmissionError(
                f"map for {robot}: max gradient {q.max_gradient:.3g} over the workspace box "
                f"exceeds the limit {cfg.max_gradient:.3g}; pass force=True to use it anyway"
            )

    def set_gripper(self, robot: str, closure: float) -> None:
        """Gripper command for `robot`: closure in [0, 1] (0 open, 1 closed)."""
        if self.core.role(robot) is None:
            raise SimError(f"robot: unknown robot {robot!r}; the loop has {list(self._names)}")
        try:
            c = float(closure)
        except (TypeError, ValueError):
            raise SimError(f"closure: must be a number in [0, 1], got {closure!r}") from None
        if not 0.0 <= c <= 1.0:
            raise SimError(f"closure: must lie in [0, 1], got {closure!r}")
        with self._lock:
            self._gripper[robot] = c

    def report_fault(self, code: Fault, detail: str) -> None:
        """A fault seen outside the loop (the controller node: server silent); the arms stop
        at once and the next tick latches it."""
        with self._lock:
            self._fault = (code, detail)
        self._send_zeros()

    def add_listener(self, callback: Any) -> None:
        """Call `callback(snapshot)` on the loop's thread after every tick (keep it short)."""
        with self._lock:
            self._listeners.append(callback)

    def remove_listener(self, callback: Any) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    def _estop_pending(self) -> bool:
        latched = self.core.estop_latched
        for cmd in self._commands:
            if cmd is Command.ESTOP:
                latched = True
            elif cmd is Command.RESET:
                latched = False
        return latched

    def _send_zeros(self) -> None:
        for robot in self._names:
            # Best effort: the loop keeps commanding zero; the fault is already latched.
            with contextlib.suppress(BackendError):
                self.backend.send_joint_velocities(robot, np.zeros(6))

    # ---------------------------------------------------------------- running
    def start(self) -> None:
        """Run the loop on its own thread at `rate_hz` (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_event.clear()
        self._wake.clear()
        if self.config.switch_interval_s is not None:
            self._old_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(min(self._old_switch_interval, self.config.switch_interval_s))
        self._thread = threading.Thread(target=self._run, name="replica-control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread; every arm is sent zero velocity (idempotent)."""
        self._stop_event.set()
        self._wake.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                raise SimError(f"loop: the thread did not stop within {timeout_s} s")
        self._thread = None
        if self._old_switch_interval is not None:
            sys.setswitchinterval(self._old_switch_interval)
            self._old_switch_interval = None
        self._send_zeros()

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
        fifo, nice = raise_thread_priority(self.config.sched_fifo_priority, self.config.thread_nice)
        if fifo is not None:
            self.sched_fifo = fifo
        if nice is not None:
            self.priority_raised = nice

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
        spacing = self.config.wake_min_spacing
        next_t = time.perf_counter()
        prev_start: float | None = None
        woken = False
        while not self._stop_event.is_set():
            next_t += period
            with self._tick_cond:
                self._ticking = True
            start = time.perf_counter()
            # The world does not wait for a late tick: advance the clock (and the twin) by the
            # time that really passed (bounded: kp * dt stays far below 1).
            elapsed = period if prev_start is None else start - prev_start
            prev_start = start
            dt_s = min(elapsed if woken else max(elapsed, period), max(4 * period, MAX_CATCH_UP_S))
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
            woken = False
            delay = next_t - now
            if delay <= 0:
                continue
            if spacing is None:
                time.sleep(delay)
                continue
            if not self._wake.wait(delay):
                continue
            # An input came in (or had come during the tick): tick for it now, not at the
            # slot, once the spacing since this tick's start has passed.
            self._wake.clear()
            hold = min(start + spacing * period, next_t) - time.perf_counter()
            if hold > 0:
                time.sleep(hold)
            now = time.perf_counter()
            if now < next_t:
                woken = True
                next_t = now  # this tick's slot: its deadline is one period from now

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
        with self._lock:
            commands, self._commands = tuple(self._commands), []
            maps, self._maps = tuple(self._maps), []
            target, self._target = self._target, None
            gripper, self._gripper = self._gripper, {}
            feedforward, self._feedforward = self._feedforward, None
            fault, self._fault = self._fault, None
            listeners = list(self._listeners)
            self.inputs_taken += 1
            take = self.inputs_taken
        t_read = time.perf_counter()
        states = {}
        try:
            for robot in self._names:
                states[robot] = self.backend.read_state(robot)
        except (BackendError, SimError) as exc:
            fault = (Fault.BACKEND, str(exc))
        stats = self._stats
        timing = Timing(
            rate_hz=stats.rate_hz,
            tick_p50_ms=stats.p50_ms if stats.n else 0.0,
            tick_p99_ms=stats.p99_ms if stats.n else 0.0,
            deadline_misses=self._deadline_misses,
            last_tick_ms=self._last_tick_s * 1e3,
            running=self.running,
            stamp_s=time.monotonic(),
        )
        inputs = StepInputs(
            target=target,
            commands=commands,
            maps=maps,
            gripper=gripper,
            feedforward=feedforward,
            fault=fault,
            timing=timing,
        )
        t_step = time.perf_counter()
        out = self.core.step(inputs, states, dt)
        t_send = time.perf_counter()
        with self._lock:
            # An e-stop that came in while this tick computed wins over its commands.
            estop_now = Command.ESTOP in self._commands
        t_backend = t_send
        try:
            for robot, cmd in out.commands.items():
                self.backend.send_joint_velocities(robot, np.zeros(6) if estop_now else cmd)
            for robot, c in out.gripper.items():
                self.backend.send_gripper(robot, c)
            t_backend = time.perf_counter()
            self.backend.step(dt)
        except (BackendError, SimError) as exc:
            self.core.fault_now(Fault.BACKEND, str(exc))
            self._send_zeros()
        end = time.perf_counter()
        self.last_parts_s = {
            "read": t_step - t_read,
            **out.parts_s,
            "step": t_send - t_step,
            "send": t_backend - t_send,
            "backend_step": end - t_backend,
            "tick": end - t_read,
        }
        self._snapshot = out.snapshot
        self.published_take = take
        for callback in listeners:
            try:
                callback(out.snapshot)
            except Exception:
                with self._lock:
                    if callback in self._listeners:
                        self._listeners.remove(callback)
