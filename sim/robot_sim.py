"""`RobotSim`: the robot side of the Zenoh link, a MuJoCo twin standing in for real UR cells.

It speaks what the ROS 2 `ur_robot_driver` speaks through zenoh-bridge-ros2dds (see
`sim.zenoh_backend`): velocity commands in, `joint_states` out, per robot namespace. Like a
real cell configured for teleoperation, it stops an arm whose commands stop arriving for
`command_timeout_s` (100 ms): on a real UR, ur_rtde's `setWatchdog` or the driver's
controller timeout does this.

Ticks: a tick applies the latest commands, steps the twin and publishes every arm's state.
A tick runs as soon as every commanded arm (one with a command in the last
`command_timeout_s`) has a new command (after a clock tick: as soon as the arms it lacked
have theirs), but never sooner than half a period after the previous tick; otherwise on the
clock, 1.5 periods after a command tick (a command is missing) and then every `1 / rate_hz`.
The twin is stepped in whole MuJoCo steps so that its time follows the wall clock (at least
one step a tick: it runs ahead only while commands come faster than the rate). The command
that completes the set runs the tick at once in Zenoh's callback: handing it to the tick
thread cost ~0.2 ms typical and over 1 ms at p99 on a 2-core machine. With `fixed_rate=True`
it ticks every `1 / rate_hz` only, like a ros2_control loop, which adds up to one period to a
command's round trip.

Attachments (`sim.zenoh_backend.STAMP_FORMAT`): each state carries its own sequence number
and the sequence number of the last command applied to that arm. `stats_key` answers Zenoh
queries with the counters as JSON.
"""

from __future__ import annotations

import contextlib
import json
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.backend import RobotBackend
from sim.cdr import CdrError, decode_float64_array, encode_joint_state
from sim.errors import BackendError
from sim.zenoh_backend import STAMP_FORMAT, read_stamps
from sim.zenoh_session import (
    COMMAND_TOPIC,
    GRIPPER_TOPIC,
    STATE_TOPIC,
    ZenohConfig,
    open_session,
    ros_key,
)

STATS_TOPIC = "replica/robot_sim/stats"
_CATCH_UP_PERIODS = 5


@dataclass(frozen=True)
class RobotSimConfig:
    """robots: the arms to serve (names of the twin's arms, also their namespaces by default).

    zenoh: session and key settings (usually `listen=("tcp/127.0.0.1:PORT",)`).
    rate_hz: state rate [Hz]; command_timeout_s: watchdog that zeroes an arm's velocities [s].
    """

    robots: tuple[str, ...]
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    rate_hz: float = 500.0
    command_timeout_s: float = 0.1
    fixed_rate: bool = False

    def __post_init__(self) -> None:
        if not self.robots or len(set(self.robots)) != len(self.robots):
            raise BackendError(f"robots: need distinct robot names, got {list(self.robots)}")
        if not 0 < self.rate_hz <= 2000:
            raise BackendError(f"rate_hz: must be in (0, 2000], got {self.rate_hz}")
        if not self.command_timeout_s > 0:
            raise BackendError(f"command_timeout_s: must be > 0, got {self.command_timeout_s}")


@dataclass(frozen=True)
class RobotSimStats:
    """Counters of one served arm."""

    robot: str
    commands_received: int
    commands_rejected: int
    commands_lost: int
    states_published: int
    watchdog_stops: int
    watchdog_active: bool
    last_command_seq: int
    last_error: str | None


class _Arm:
    def __init__(self, robot: str, names: tuple[str, ...], config: ZenohConfig) -> None:
        self.robot = robot
        self.names = names
        self.wire_names = (*config.joints(robot), config.gripper_joint)
        self.command_key = config.key(robot, COMMAND_TOPIC)
        self.gripper_key = config.key(robot, GRIPPER_TOPIC)
        self.state_key = config.key(robot, STATE_TOPIC)
        self.command = np.zeros(len(names))
        self.command_t = -float("inf")
        self.command_seq = 0
        self.applied_seq = 0
        self.gripper: float | None = None
        self.received = 0
        self.rejected = 0
        self.lost = 0
        self.published = 0
        self.watchdog_stops = 0
        self.watchdog_active = True
        self.last_error: str | None = None
        self.publisher: Any = None


class RobotSim:
    """Serve the arms `config.robots` of `backend` (a twin, usually `sim.MujocoBackend`) over
    Zenoh until `stop()`. `start()` runs the ticks on a thread; `run(duration_s)` in the caller.
    """

    def __init__(self, backend: RobotBackend, config: RobotSimConfig) -> None:
        unknown = [r for r in config.robots if r not in tuple(backend.robots)]
        if unknown:
            raise BackendError(
                f"robots: {unknown} are not arms of the twin (it has {list(backend.robots)})"
            )
        self.backend = backend
        self.config = config
        zc = config.zenoh
        for robot in config.robots:
            if len(zc.joints(robot)) != len(backend.joint_names(robot)):
                raise BackendError(
                    f"zenoh.joint_names.{robot}: {len(zc.joints(robot))} names for an arm with "
                    f"{len(backend.joint_names(robot))} joints"
                )
        self._arms = {r: _Arm(r, tuple(backend.joint_names(r)), zc) for r in config.robots}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._ticks = 0
        self._pending: set[str] = set()
        # After a clock tick, the arms whose new command it did not have: their arrival is the
        # next tick (instead of waiting for every arm's next command, a period later).
        self._awaited: set[str] | None = None
        # One ticker at a time (the tick thread or a command callback), with its schedule.
        self._tick_lock = threading.Lock()
        self._period = 1.0 / config.rate_hz
        model = getattr(backend, "model", None)
        self._timestep = float(model.opt.timestep) if model is not None else self._period
        self._t0 = time.monotonic()
        self._last = self._t0
        self._deadline = self._t0 + self._period
        self._steps_done = 0
        self._running_ticks = False
        self.error: str | None = None
        self._session = open_session(zc)
        self.stats_key = ros_key(STATS_TOPIC, zc.namespace_prefix)
        self._entities: list[Any] = []
        try:
            for arm in self._arms.values():
                # Not express: batching absorbs a stalled I/O thread (see ZenohBackend).
                arm.publisher = self._session.declare_publisher(arm.state_key)
                self._entities.append(
                    self._session.declare_subscriber(
                        arm.command_key, lambda s, arm=arm: self._on_command(arm, s)
                    )
                )
                self._entities.append(
                    self._session.declare_subscriber(
                        arm.gripper_key, lambda s, arm=arm: self._on_gripper(arm, s)
                    )
                )
            self._entities.append(
                self._session.declare_queryable(self.stats_key, self._on_stats_query)
            )
        except Exception as exc:
            self._session.close()
            raise BackendError(f"zenoh: cannot declare the robot keys: {exc}") from None

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise BackendError("robot-sim: already started")
        self._thread = threading.Thread(target=self.run, name="robot-sim", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        """True while the tick thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        """Stop ticking, zero every arm and close the session. Idempotent."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        # A command callback checks _stop under this lock: none ticks after we pass it.
        with self._tick_lock:
            self._running_ticks = False
        with self._lock:
            if self._session is None:
                return
            session, self._session = self._session, None
        for robot in self._arms:
            # A closed twin is already stopped.
            with contextlib.suppress(BackendError):
                self.backend.send_joint_velocities(robot, np.zeros(len(self._arms[robot].names)))
        for entity in self._entities:
            with contextlib.suppress(Exception):  # gone with the session already
                entity.undeclare()
        session.close()

    def run(self, duration_s: float | None = None) -> None:
        """Tick until `stop()` (or for duration_s [s])."""
        period = self._period
        with self._tick_lock:
            self._t0 = self._last = time.monotonic()
            self._deadline = self._t0 + period
            self._steps_done = 0
            self._running_ticks = True
        end = float("inf") if duration_s is None else self._t0 + duration_s
        try:
            while not self._stop.is_set() and self.error is None:
                now = time.monotonic()
                if now >= end:
                    break
                with self._tick_lock:
                    deadline, last = self._deadline, self._last
                woken = False
                if now < deadline:
                    if self.config.fixed_rate:
                        time.sleep(deadline - now)
                    else:
                        woken = self._wake.wait(deadline - now)
                    if self._stop.is_set():
                        break
                    now = time.monotonic()
                    if woken:
                        with self._tick_lock:
                            wait = self._early_by(now)
                        if wait > 0:
                            time.sleep(wait)
                            now = time.monotonic()
                with self._tick_lock:
                    if self._last != last:
                        continue  # a command callback ticked meanwhile: a new schedule
                    self._tick_scheduled(now, woken)
        finally:
            with self._tick_lock:
                self._running_ticks = False

    def _tick_scheduled(self, now: float, on_command: bool) -> None:
        """One tick at `now` and the next deadline (`_tick_lock` held)."""
        period = self._period
        with self._lock:
            self._wake.clear()
            if on_command:
                self._awaited = None
            else:
                missing = self._commanded(now) - self._pending
                self._awaited = missing or None
            self._pending.clear()
        # Clock ticks keep their schedule (the rate holds on average despite late wake-ups);
        # after a stall of more than _CATCH_UP_PERIODS the schedule restarts instead of
        # bursting. A command tick allows 1.5 periods for the next commands: with commands at
        # the rate, a clock tick at exactly one period would race them and run a command a
        # hair late a whole period late.
        late = now - self._deadline > _CATCH_UP_PERIODS * period
        if on_command:
            self._deadline = now + 1.5 * period
        else:
            self._deadline = now + period if late else self._deadline + period
        self._last = now
        # Step whole MuJoCo steps so the twin's clock follows the wall clock.
        owed = round((now - self._t0) / self._timestep) - self._steps_done
        n = max(1, owed)
        try:
            self._tick(n * self._timestep, now)
        except Exception as exc:  # a broken twin or session: stop publishing, visibly
            self.error = f"robot-sim: tick failed: {type(exc).__name__}: {exc}"
            self._wake.set()
        self._steps_done += n

    def _commanded(self, now: float) -> set[str]:
        """Arms with a command in the last `command_timeout_s` (`_lock` held)."""
        timeout = self.config.command_timeout_s
        return {a.robot for a in self._arms.values() if now - a.command_t <= timeout}

    def _early_by(self, now: float) -> float:
        """How long a command tick at `now` must wait [s] (`_tick_lock` held): half a period
        after the last tick. A command right after a late tick is not held back; commands
        faster than the rate (a burst) cannot drive the twin at more than twice its rate."""
        return max(self._last + 0.5 * self._period - now, 0.0)

    def _tick_on_command(self) -> None:
        """Called (not holding `_lock`) when every commanded arm has a new command."""
        now = time.monotonic()
        if self.config.fixed_rate or not self._tick_lock.acquire(blocking=False):
            self._wake.set()  # the tick thread is busy ticking (or owns the schedule)
            return
        try:
            if (
                not self._running_ticks
                or self._stop.is_set()
                or self.error is not None
                or self._early_by(now) > 0
            ):
                self._wake.set()  # too early: the tick thread waits out the gap
                return
            self._tick_scheduled(now, True)
        finally:
            self._tick_lock.release()

    # --- ticks --------------------------------------------------------------------------------

    def _tick(self, dt_s: float, now: float) -> None:
        timeout = self.config.command_timeout_s
        applied: dict[str, int] = {}
        with self._lock:
            for arm in self._arms.values():
                fresh = now - arm.command_t <= timeout
                if not fresh and not arm.watchdog_active:
                    arm.watchdog_active = True
                    arm.watchdog_stops += 1
                elif fresh:
                    arm.watchdog_active = False
                cmd = arm.command if fresh else np.zeros(len(arm.names))
                self.backend.send_joint_velocities(arm.robot, cmd)
                if arm.gripper is not None:
                    self.backend.send_gripper(arm.robot, arm.gripper)
                    arm.gripper = None
                arm.applied_seq = arm.command_seq
                applied[arm.robot] = arm.applied_seq
        self.backend.step(dt_s)
        stamp = time.time()
        self._seq += 1
        self._ticks += 1
        # Every arm's message first, then the puts back to back: the last arm's state does
        # not wait for the others' encoding, and the puts share the transport's wake-up.
        out = []
        for arm in self._arms.values():
            st = self.backend.read_state(arm.robot)
            grip = st.gripper if np.isfinite(st.gripper) else 0.0
            payload = encode_joint_state(
                arm.wire_names,
                np.append(st.positions, grip),
                np.append(st.velocities, 0.0),
                stamp_s=stamp,
            )
            out.append((arm, payload, struct.pack(STAMP_FORMAT, self._seq, applied[arm.robot])))
        for arm, payload, attachment in out:
            arm.publisher.put(payload, attachment=attachment)
            arm.published += 1

    # --- Zenoh callbacks ----------------------------------------------------------------------

    def _on_command(self, arm: _Arm, sample: Any) -> None:
        now = time.monotonic()
        try:
            v = decode_float64_array(sample.payload.to_bytes())
            if v.shape != (len(arm.names),):
                # The UR driver's JointGroupVelocityController drops these too (silently there).
                raise CdrError(f"{len(v)} velocities for {len(arm.names)} joints")
            if not np.all(np.isfinite(v)):
                raise CdrError("non-finite velocities")
        except CdrError as exc:
            with self._lock:
                arm.rejected += 1
                arm.last_error = f"{arm.robot}: rejected a command: {exc}"
            return
        seq = read_stamps(sample)[0] or 0
        timeout = self.config.command_timeout_s
        with self._lock:
            commanded = {a.robot for a in self._arms.values() if now - a.command_t <= timeout}
            commanded.add(arm.robot)
            self._pending.add(arm.robot)
            awaited = self._awaited & commanded if self._awaited else set()
            complete = self._pending >= (awaited or commanded)
            if seq > 0:
                if arm.command_seq > 0 and seq > arm.command_seq + 1:
                    arm.lost += seq - arm.command_seq - 1
                arm.command_seq = seq
            arm.command = v
            arm.command_t = now
            arm.received += 1
        if complete:
            self._tick_on_command()

    def _on_gripper(self, arm: _Arm, sample: Any) -> None:
        try:
            v = decode_float64_array(sample.payload.to_bytes())
            if v.shape != (1,) or not 0.0 <= v[0] <= 1.0:
                raise CdrError(f"gripper command must be one closure in [0, 1], got {v.tolist()}")
        except CdrError as exc:
            with self._lock:
                arm.rejected += 1
                arm.last_error = f"{arm.robot}: rejected a gripper command: {exc}"
            return
        with self._lock:
            arm.gripper = float(v[0])

    def _on_stats_query(self, query: Any) -> None:
        body = json.dumps(
            {"ticks": self._ticks, "robots": {s.robot: s.__dict__ for s in self.stats()}}
        )
        query.reply(self.stats_key, body.encode())

    def stats(self) -> tuple[RobotSimStats, ...]:
        with self._lock:
            return tuple(
                RobotSimStats(
                    robot=a.robot,
                    commands_received=a.received,
                    commands_rejected=a.rejected,
                    commands_lost=a.lost,
                    states_published=a.published,
                    watchdog_stops=a.watchdog_stops,
                    watchdog_active=a.watchdog_active,
                    last_command_seq=a.command_seq,
                    last_error=a.last_error,
                )
                for a in self._arms.values()
            )


def query_stats(session: Any, key: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Ask a running robot-sim for its counters (raises BackendError when none answers)."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise BackendError(f"robot-sim: no answer on '{key}' within {timeout_s} s")


def serve_twin(
    robots: Sequence[str], zenoh: ZenohConfig, *, rate_hz: float = 500.0, fixed_rate: bool = False
) -> RobotSim:
    """A started `RobotSim` over a fresh MuJoCo twin of the paper's cell."""
    from sim.config import paper_cell
    from sim.mujoco_backend import MujocoBackend

    config = RobotSimConfig(tuple(robots), zenoh, rate_hz=rate_hz, fixed_rate=fixed_rate)
    sim = RobotSim(MujocoBackend(paper_cell()), config)
    sim.start()
    return sim
