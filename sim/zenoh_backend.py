"""`ZenohBackend`: real (or simulated) arms reached over Zenoh, as zenoh-bridge-ros2dds carries
the topics of the ROS 2 `ur_robot_driver`.

Per robot, with `<ns>` = bridge namespace prefix + the robot's ROS namespace:
- command `<ns>/forward_velocity_controller/commands`: `std_msgs/msg/Float64MultiArray`, the
  joint velocities [rad/s] in `joint_names` order (the driver's `JointGroupVelocityController`
  drops messages of the wrong length without a word, so lengths are checked here);
- state `<ns>/joint_states`: `sensor_msgs/msg/JointState`, joints matched by name;
- gripper `<ns>/gripper_forward_controller/commands`: `Float64MultiArray` with one value, the
  closure in [0, 1]; its measured closure is the `gripper` joint of `joint_states`.

Faults (an optional extension of `RobotBackend`, read with `getattr(backend, "fault", None)`):
a robot is faulted while its latest state is older than `state_timeout_s`, before its first
state, and for `state_timeout_s` after a break in its state stream (a sequence gap or restart).
While a robot is faulted, `read_state` raises `BackendError` naming the robot and the reason
(so a loop that latches backend errors stops and needs a reset), and its velocity commands
are not sent: one zero command goes out when the fault begins, then the far side's own
watchdog holds the arm. The fault clears by itself once fresh states flow again; the loop's
reset then resumes. Payloads that do not decode, or lack a joint, are counted and ignored.

Sequence numbers and round trips travel in the Zenoh attachment (`STAMP_FORMAT`: command seq
on commands; state seq and the last applied command seq on states). The ROS payload stays
exactly what the driver expects; the bridge simply drops attachments, and then gaps are found
from the header stamps instead.
"""

from __future__ import annotations

import contextlib
import struct
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.backend import JointState
from sim.cdr import CdrError, decode_joint_state, encode_float64_array
from sim.errors import BackendError
from sim.zenoh_session import (
    COMMAND_TOPIC,
    GRIPPER_TOPIC,
    STATE_TOPIC,
    UR_JOINT_NAMES,
    ZenohConfig,
    open_session,
)

__all__ = [
    "STAMP_FORMAT",
    "UR_JOINT_NAMES",
    "BackendHealth",
    "RobotLinkHealth",
    "ZenohBackend",
    "ZenohConfig",
]

STAMP_FORMAT = "<QQ"
"""Attachment layout: two little-endian uint64 (commands: seq, 0; states: seq, command seq)."""
_STAMP_BYTES = struct.calcsize(STAMP_FORMAT)
_ROUND_TRIPS_KEPT = 200_000
_SENT_KEPT = 4096


@dataclass(frozen=True)
class RobotLinkHealth:
    """The Zenoh link of one robot. Ages in seconds, NaN before the first state."""

    robot: str
    command_key: str
    state_key: str
    fault: str | None
    state_age_s: float
    states_received: int
    states_malformed: int
    states_lost: int
    commands_sent: int
    commands_suppressed: int
    last_error: str | None


@dataclass(frozen=True)
class BackendHealth:
    """Summary of every robot link: `ok` when no robot is faulted."""

    ok: bool
    robots: tuple[RobotLinkHealth, ...]


class _Link:
    """Mutable per-robot state, guarded by the backend's lock."""

    def __init__(self, robot: str, names: tuple[str, ...], config: ZenohConfig) -> None:
        self.robot = robot
        self.names = names
        self.command_key = config.key(robot, COMMAND_TOPIC)
        self.state_key = config.key(robot, STATE_TOPIC)
        self.gripper_key = config.key(robot, GRIPPER_TOPIC)
        self.state: JointState | None = None
        self.remote_seq: int | None = None
        self.remote_stamp_s: float | None = None
        self.local_seq = 0
        self.fault: str | None = None
        self.gap: str | None = None
        self.gap_t = -float("inf")
        self.states_received = 0
        self.states_malformed = 0
        self.states_lost = 0
        self.commands_sent = 0
        self.commands_suppressed = 0
        self.command_seq = 0
        self.last_echo = 0
        self.last_error: str | None = None
        self.sent_at: dict[int, float] = {}
        self.round_trips_s: deque[float] = deque(maxlen=_ROUND_TRIPS_KEPT)
        self.publisher: Any = None
        self.gripper_publisher: Any = None


class ZenohBackend:
    """`RobotBackend` for arms behind Zenoh (one ROS namespace per robot).

    robots: robot names (also their default ROS namespaces). Opening never waits for the
    arms; use `wait_for_states(timeout_s)` to wait for the first joint states.
    """

    def __init__(self, robots: Sequence[str], config: ZenohConfig | None = None) -> None:
        self._config = config or ZenohConfig()
        names = tuple(robots)
        if not names or len(set(names)) != len(names):
            raise BackendError(f"robots: need distinct robot names, got {list(names)}")
        self._lock = threading.Lock()
        self._closed = False
        self._links = {r: _Link(r, self._config.joints(r), self._config) for r in names}
        self._robots = names
        self._session = open_session(self._config)
        self._subscribers: list[Any] = []
        try:
            for link in self._links.values():
                # Not express: batching absorbs a stalled I/O thread, where express messages
                # fill the small transmission queue and get dropped (seen under load).
                link.publisher = self._session.declare_publisher(link.command_key)
                link.gripper_publisher = self._session.declare_publisher(link.gripper_key)
                self._subscribers.append(
                    self._session.declare_subscriber(
                        link.state_key, lambda sample, link=link: self._on_state(link, sample)
                    )
                )
        except Exception as exc:
            self._session.close()
            raise BackendError(f"zenoh: cannot declare the robot keys: {exc}") from None

    # --- RobotBackend -------------------------------------------------------------------------

    @property
    def robots(self) -> tuple[str, ...]:
        return self._robots

    @property
    def config(self) -> ZenohConfig:
        return self._config

    @property
    def session(self) -> Any:
        """The open `zenoh.Session` (for diagnostics such as `sim.robot_sim.query_stats`)."""
        return self._session

    def joint_names(self, robot: str) -> tuple[str, ...]:
        return self._link(robot).names

    def read_state(self, robot: str) -> JointState:
        """Latest state of `robot`; raises BackendError (the reason) while `robot` is faulted."""
        link = self._link(robot)
        with self._lock:
            fault = self._update_fault(link, time.monotonic())
            state = link.state
        if fault is not None or state is None:
            raise BackendError(fault or f"{robot}: no joint state")
        return state

    def send_joint_velocities(self, robot: str, velocities: np.ndarray) -> None:
        """Publish (n,) joint velocities [rad/s]; not sent while `robot` is faulted."""
        link = self._link(robot)
        v = np.asarray(velocities, dtype=np.float64)
        if v.shape != (len(link.names),):
            raise BackendError(
                f"{robot}: velocity command has shape {v.shape}, the "
                f"forward_velocity_controller needs ({len(link.names)},) for {list(link.names)}"
            )
        if not np.all(np.isfinite(v)):
            raise BackendError(f"{robot}: velocity command is not finite: {v.tolist()}")
        now = time.monotonic()
        with self._lock:
            self._ensure_open()
            if self._update_fault(link, now) is not None:
                link.commands_suppressed += 1
                return
            seq = self._next_seq(link, now)
        self._put(link, link.publisher, encode_float64_array(v), seq)

    def send_gripper(self, robot: str, closure: float) -> None:
        """Publish a gripper closure in [0, 1] (0 open, 1 closed)."""
        link = self._link(robot)
        c = float(closure)
        if not 0.0 <= c <= 1.0:
            raise BackendError(f"{robot}: gripper closure must be in [0, 1], got {closure}")
        with self._lock:
            self._ensure_open()
        self._put(link, link.gripper_publisher, encode_float64_array([c]), 0)

    def step(self, dt_s: float) -> None:
        """Nothing to integrate: the arms move on their own."""

    def close(self) -> None:
        """Send zero velocities to every healthy arm, then close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            stop = [lk for lk in self._links.values() if lk.fault is None and lk.state is not None]
        for link in stop:
            self._put(link, link.publisher, encode_float64_array(np.zeros(len(link.names))), 0)
        with self._lock:
            self._closed = True
        for sub in self._subscribers:
            with contextlib.suppress(Exception):  # gone with the session; closing never fails
                sub.undeclare()
        self._session.close()

    # --- fault extension ----------------------------------------------------------------------

    def fault(self, robot: str) -> str | None:
        """Why `robot` is faulted now (no state yet, stale states, a recent gap), or None."""
        link = self._link(robot)
        with self._lock:
            return self._update_fault(link, time.monotonic())

    def health(self) -> BackendHealth:
        """Per-robot link counters and faults."""
        now = time.monotonic()
        out = []
        for link in self._links.values():
            fault = self.fault(link.robot)
            with self._lock:
                age = now - link.state.stamp_s if link.state is not None else float("nan")
                out.append(
                    RobotLinkHealth(
                        robot=link.robot,
                        command_key=link.command_key,
                        state_key=link.state_key,
                        fault=fault,
                        state_age_s=age,
                        states_received=link.states_received,
                        states_malformed=link.states_malformed,
                        states_lost=link.states_lost,
                        commands_sent=link.commands_sent,
                        commands_suppressed=link.commands_suppressed,
                        last_error=link.last_error,
                    )
                )
        return BackendHealth(ok=all(h.fault is None for h in out), robots=tuple(out))

    def wait_for_states(self, timeout_s: float) -> bool:
        """Wait up to timeout_s [s] until every robot has a fresh state; True if they all do."""
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            with self._lock:
                ready = all(
                    lk.state is not None and now - lk.state.stamp_s <= self._timeout
                    for lk in self._links.values()
                )
            if ready or now >= deadline:
                return ready
            time.sleep(0.005)

    def take_round_trips_s(self, robot: str) -> np.ndarray:
        """Command-to-state round trips [s] (K,) measured since the last call, then forgotten.

        A round trip runs from publishing a command to receiving the first state that reports
        it as applied (needs a robot side that echoes the command seq, like `replica robot-sim`).
        """
        link = self._link(robot)
        with self._lock:
            out = np.array(link.round_trips_s, dtype=np.float64)
            link.round_trips_s.clear()
        return out

    # --- internals ----------------------------------------------------------------------------

    @property
    def _timeout(self) -> float:
        return self._config.state_timeout_s

    def _link(self, robot: str) -> _Link:
        link = self._links.get(robot)
        if link is None:
            raise BackendError(f"robot: unknown robot '{robot}' (known: {list(self._robots)})")
        return link

    def _ensure_open(self) -> None:
        if self._closed:
            raise BackendError("zenoh backend: closed")

    def _next_seq(self, link: _Link, now: float) -> int:
        link.command_seq += 1
        link.commands_sent += 1
        link.sent_at[link.command_seq] = now
        if len(link.sent_at) > _SENT_KEPT:
            for old in list(link.sent_at)[: len(link.sent_at) - _SENT_KEPT]:
                del link.sent_at[old]
        return link.command_seq

    def _put(self, link: _Link, publisher: Any, payload: bytes, seq: int) -> None:
        try:
            publisher.put(payload, attachment=struct.pack(STAMP_FORMAT, seq, 0))
        except Exception as exc:  # a closed or broken session must not kill the control loop
            with self._lock:
                link.last_error = f"publish on '{link.command_key}' failed: {exc}"

    def _update_fault(self, link: _Link, now: float) -> str | None:
        """Evaluate the fault of `link` (lock held); sends one zero command when it begins."""
        if link.state is None:
            fault: str | None = f"{link.robot}: no joint state received yet on '{link.state_key}'"
        elif now - link.state.stamp_s > self._timeout:
            fault = (
                f"{link.robot}: joint states stale ({(now - link.state.stamp_s) * 1e3:.0f} ms > "
                f"{self._timeout * 1e3:.0f} ms) on '{link.state_key}'"
            )
        elif now - link.gap_t <= self._timeout:
            fault = link.gap
        else:
            fault = None
        if fault is not None and link.fault is None and link.state is not None:
            link.last_error = fault
            self._send_zero(link)
        link.fault = fault
        return fault

    def _send_zero(self, link: _Link) -> None:
        if self._closed:
            return
        # Best effort: the far side's own watchdog stops the arm anyway.
        with contextlib.suppress(Exception):
            link.publisher.put(
                encode_float64_array(np.zeros(len(link.names))),
                attachment=struct.pack(STAMP_FORMAT, 0, 0),
            )

    def _on_state(self, link: _Link, sample: Any) -> None:
        now = time.monotonic()
        try:
            msg = decode_joint_state(sample.payload.to_bytes())
            index = {name: i for i, name in enumerate(msg.names)}
            missing = [n for n in link.names if n not in index]
            if missing:
                raise CdrError(f"joint_states lacks joints {missing}")
            order = [index[n] for n in link.names]
            positions = msg.positions[order]
            velocities = msg.velocities[order] if len(msg.velocities) else np.zeros(len(order))
            if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(velocities))):
                raise CdrError("joint_states has non-finite positions or velocities")
            g = index.get(self._config.gripper_joint)
            gripper = float(msg.positions[g]) if g is not None else float("nan")
            remote_seq, echo = read_stamps(sample)
        except CdrError as exc:
            with self._lock:
                link.states_malformed += 1
                link.last_error = f"{link.robot}: ignored a state: {exc}"
            return
        with self._lock:
            if self._closed:
                return
            gap = self._gap(link, remote_seq, msg.stamp_s)
            if gap is not None:
                link.gap = f"{link.robot}: {gap} on '{link.state_key}'"
                link.gap_t = now
            link.remote_seq = remote_seq
            link.remote_stamp_s = msg.stamp_s
            link.local_seq += 1
            link.states_received += 1
            if echo > link.last_echo:
                sent = link.sent_at.pop(echo, None)
                if sent is not None:
                    link.round_trips_s.append(now - sent)
                link.last_echo = echo
            elif echo < link.last_echo:  # the robot side restarted its command count
                link.last_echo = echo
            positions.flags.writeable = False
            velocities.flags.writeable = False
            link.state = JointState(
                robot=link.robot,
                names=link.names,
                positions=positions,
                velocities=velocities,
                stamp_s=now,
                seq=remote_seq if remote_seq is not None else link.local_seq,
                gripper=gripper,
            )

    def _gap(self, link: _Link, remote_seq: int | None, stamp_s: float) -> str | None:
        """Describe a break in the state stream, counting lost states (lock held)."""
        if remote_seq is not None and link.remote_seq is not None:
            if remote_seq == link.remote_seq + 1:
                return None
            if remote_seq > link.remote_seq + 1:
                lost = remote_seq - link.remote_seq - 1
                link.states_lost += lost
                return f"sequence gap: {lost} joint states lost"
            return f"sequence restarted ({link.remote_seq} -> {remote_seq})"
        if remote_seq is None and link.remote_stamp_s is not None:
            # Without attachments (through the ROS bridge) the header stamps show the gaps.
            jump = stamp_s - link.remote_stamp_s
            if jump > self._timeout:
                return f"state gap of {jump * 1e3:.0f} ms in header stamps"
            if jump < 0:
                return f"header stamp went back by {-jump * 1e3:.1f} ms"
        return None


def read_stamps(sample: Any) -> tuple[int | None, int]:
    """The two numbers of a sample's `STAMP_FORMAT` attachment: (seq, second), or (None, 0)
    without a well-formed one (the ROS bridge drops attachments)."""
    att = sample.attachment
    if att is None:
        return None, 0
    raw = att.to_bytes()
    if len(raw) != _STAMP_BYTES:
        return None, 0
    seq, echo = struct.unpack(STAMP_FORMAT, raw)
    return int(seq), int(echo)
