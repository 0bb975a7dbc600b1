"""A ROS 2-shaped UR driver on plain DDS: the MuJoCo twin of the cell behind the DDS topics of
`ur_robot_driver`, written against Cyclone DDS only (no ROS install).

Per arm (namespace `<ns>` = the arm's name), exactly what rmw_cyclonedds puts on the wire for
an rclcpp node in namespace `/<ns>`:
- reader `rt/<ns>/forward_velocity_controller/commands`, `std_msgs::msg::dds_::Float64MultiArray_`
  (the JointGroupVelocityController's; a command of the wrong length or not finite is dropped
  and counted, as that controller drops it);
- reader `rt/<ns>/gripper_forward_controller/commands`, one closure in [0, 1];
- writer `rt/<ns>/joint_states`, `sensor_msgs::msg::dds_::JointState_` at `--rate-hz` (500, the
  UR driver's controller rate), the six UR joint names plus `gripper`, header stamped with the
  wall clock at the measurement;
- QoS: the ROS 2 default profile both ways (reliable, volatile, keep last 10), XCDR1 payloads;
- `ros_discovery_info` announcing one node `/<ns>/ur_twin_driver` owning those readers and
  writers (zenoh-bridge-ros2dds routes the topics of announced nodes only).

Ticks follow `replica robot-sim`: a tick runs when every commanded arm has a new command (never
sooner than half a period after the last), else on the clock (1.5 periods after a command tick,
then every period). Its own watchdog zeroes an arm's velocities `--command-timeout-s` (0.1 s)
after its last command: the clock wakes for it, so the zero goes out within a tick of it.

On SIGTERM/SIGINT it prints its counters as one JSON line (`dds-driver: stats {...}`); with
`--record PATH` it also writes every command it decoded (arm, receive time on the monotonic
clock, the values, the header stamp of the first state that reported it applied) and every
watchdog stop, which is how the interop suite and `replica bench zenoh --via-bridge` see the
DDS side.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.zenoh_session import COMMAND_TOPIC, GRIPPER_TOPIC, STATE_TOPIC, UR_JOINT_NAMES

NODE_NAME = "ur_twin_driver"
GRIPPER_JOINT = "gripper"
# A fixed permutation of the seven published names for `--joint-order shuffled`: replica must
# match joints by name (the UR driver's joint_state_broadcaster does not use command order).
SHUFFLED = (5, 6, 2, 0, 4, 1, 3)


@dataclass
class _Arm:
    robot: str
    names: tuple[str, ...]
    command: np.ndarray
    command_t: float = -math.inf
    gripper: float | None = None
    pending: bool = False
    received: int = 0
    rejected: int = 0
    published: int = 0
    watchdog_active: bool = True
    watchdog_stops: int = 0
    last_error: str | None = None
    # Index into the record of the latest command not yet applied by a tick.
    unapplied: int | None = None
    writer: Any = None
    readers: list[Any] = field(default_factory=list)


class DdsDriver:
    """Serve `robots` of a fresh MuJoCo twin of the paper's cell over DDS domain `domain`."""

    def __init__(
        self,
        robots: tuple[str, ...],
        *,
        domain: int,
        rate_hz: float = 500.0,
        command_timeout_s: float = 0.1,
        joint_order: str = "command",
        record: bool = False,
    ) -> None:
        from cyclonedds.core import Listener, Policy, Qos
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic
        from cyclonedds.util import duration

        from interop import ros2_types as ros
        from sim.config import paper_cell
        from sim.mujoco_backend import MujocoBackend

        self._ros = ros
        self.twin = MujocoBackend(paper_cell())
        unknown = [r for r in robots if r not in self.twin.robots]
        if unknown or not robots:
            raise SystemExit(f"dds-driver: error: --robots: {unknown} are not arms of the twin")
        self.period_s = 1.0 / rate_hz
        self.command_timeout_s = command_timeout_s
        self._timestep = float(self.twin.model.opt.timestep)
        wire = (*UR_JOINT_NAMES, GRIPPER_JOINT)
        self._order = list(SHUFFLED) if joint_order == "shuffled" else list(range(len(wire)))
        self.wire_names = [wire[i] for i in self._order]
        self._record: list[dict[str, Any]] | None = [] if record else None
        self.watchdog_events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self._ticks = 0
        self._t0 = self._last = time.monotonic()
        self._last_on_command = False
        # After a clock tick, the commanded arms whose new command it did not have.
        self._awaited: list[_Arm] = []
        self._steps_done = 0

        # The ROS 2 default QoS profile (rclcpp's SystemDefaultsQoS on rmw_cyclonedds); XCDR1
        # as every ROS 2 rmw sends it (encapsulation 00 01), which is what replica decodes.
        qos = Qos(
            Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
            Policy.Durability.Volatile,
            Policy.History.KeepLast(10),
            Policy.DataRepresentation(use_cdrv0_representation=True),
        )
        discovery_qos = Qos(
            Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
            Policy.Durability.TransientLocal,
            Policy.History.KeepLast(1),
            Policy.DataRepresentation(use_cdrv0_representation=True),
        )
        self.participant = DomainParticipant(domain)
        self._arms: dict[str, _Arm] = {}
        nodes = []
        for robot in robots:
            arm = _Arm(robot, tuple(self.twin.joint_names(robot)), np.zeros(6))
            prefix = f"rt/{robot}/"
            t_state = Topic(self.participant, prefix + STATE_TOPIC, ros.JointState, qos=qos)
            t_cmd = Topic(self.participant, prefix + COMMAND_TOPIC, ros.Float64MultiArray, qos=qos)
            t_grip = Topic(self.participant, prefix + GRIPPER_TOPIC, ros.Float64MultiArray, qos=qos)
            arm.writer = DataWriter(self.participant, t_state, qos=qos)
            arm.readers = [
                DataReader(
                    self.participant,
                    t_cmd,
                    qos=qos,
                    listener=Listener(on_data_available=lambda r, a=arm: self._on_command(a, r)),
                ),
                DataReader(
                    self.participant,
                    t_grip,
                    qos=qos,
                    listener=Listener(on_data_available=lambda r, a=arm: self._on_gripper(a, r)),
                ),
            ]
            self._arms[robot] = arm
            nodes.append(
                ros.NodeEntitiesInfo(
                    node_namespace=f"/{robot}",
                    node_name=NODE_NAME,
                    reader_gid_seq=[_gid(ros, r) for r in arm.readers],
                    writer_gid_seq=[_gid(ros, arm.writer)],
                )
            )
        t_disc = Topic(
            self.participant, "ros_discovery_info", ros.ParticipantEntitiesInfo, qos=discovery_qos
        )
        self._discovery = DataWriter(self.participant, t_disc, qos=discovery_qos)
        gid = _gid(ros, self.participant)
        self._discovery.write(ros.ParticipantEntitiesInfo(gid=gid, node_entities_info_seq=nodes))

    # --- DDS callbacks (Cyclone's receive thread) ---------------------------------------------

    def _on_command(self, arm: _Arm, reader: Any) -> None:
        now = time.monotonic()
        for msg in reader.take(N=64):
            if not isinstance(msg, self._ros.Float64MultiArray):
                continue  # a sample info without data (writer gone)
            v = np.array(msg.data, dtype=np.float64)
            with self._lock:
                if v.shape != (len(arm.names),) or not np.all(np.isfinite(v)):
                    arm.rejected += 1
                    arm.last_error = f"{arm.robot}: dropped a command of {v.tolist()}"
                    continue
                arm.command = v
                arm.command_t = now
                arm.received += 1
                arm.pending = True
                if self._record is not None:
                    arm.unapplied = len(self._record)
                    self._record.append(
                        {"robot": arm.robot, "t": now, "data": v.tolist(), "applied_stamp": None}
                    )
        with self._lock:
            if self._stop or not self._complete(now):
                return
            if now - self._last >= 0.5 * self.period_s:
                self._tick(now, on_command=True)
            else:
                self._wake.notify()  # the clock thread waits out the half period

    def _on_gripper(self, arm: _Arm, reader: Any) -> None:
        for msg in reader.take(N=64):
            if not isinstance(msg, self._ros.Float64MultiArray):
                continue
            with self._lock:
                if len(msg.data) != 1 or not 0.0 <= msg.data[0] <= 1.0:
                    arm.rejected += 1
                    arm.last_error = f"{arm.robot}: dropped a gripper command of {msg.data}"
                    continue
                arm.gripper = float(msg.data[0])

    # --- ticks (lock held) --------------------------------------------------------------------

    def _commanded(self, now: float) -> list[_Arm]:
        return [a for a in self._arms.values() if now - a.command_t <= self.command_timeout_s]

    def _complete(self, now: float) -> bool:
        """Every arm commanded within the timeout has a new command; after a clock tick that
        lacked some arms' commands, as soon as those have theirs."""
        waiting = self._awaited or self._commanded(now)
        return bool(waiting) and all(a.pending for a in waiting)

    def _next_deadline(self) -> float:
        now = time.monotonic()
        deadline = self._last + (1.5 if self._last_on_command else 1.0) * self.period_s
        if self._complete(now):
            deadline = min(deadline, self._last + 0.5 * self.period_s)
        for arm in self._arms.values():
            if not arm.watchdog_active:  # wake exactly when its watchdog expires
                deadline = min(deadline, arm.command_t + self.command_timeout_s + 1e-4)
        return deadline

    def _tick(self, now: float, *, on_command: bool) -> None:
        self._awaited = [] if on_command else [a for a in self._commanded(now) if not a.pending]
        for arm in self._arms.values():
            fresh = now - arm.command_t <= self.command_timeout_s
            if not fresh and not arm.watchdog_active:
                arm.watchdog_active = True
                arm.watchdog_stops += 1
                self.watchdog_events.append(
                    {"robot": arm.robot, "last_command_t": arm.command_t, "stopped_t": now}
                )
            elif fresh:
                arm.watchdog_active = False
            self.twin.send_joint_velocities(arm.robot, arm.command if fresh else np.zeros(6))
            if arm.gripper is not None:
                self.twin.send_gripper(arm.robot, arm.gripper)
                arm.gripper = None
            arm.pending = False
        # Whole MuJoCo steps, so the twin's clock follows the wall clock (at least one a tick).
        owed = round((now - self._t0) / self._timestep) - self._steps_done
        n = max(1, owed)
        self.twin.step(n * self._timestep)
        self._steps_done += n
        stamp = time.time()
        sec = math.floor(stamp)
        nanosec = min(round((stamp - sec) * 1e9), 999_999_999)
        ros = self._ros
        header = ros.Header(stamp=ros.Time(sec=sec, nanosec=nanosec), frame_id="")
        for arm in self._arms.values():
            st = self.twin.read_state(arm.robot)
            grip = st.gripper if np.isfinite(st.gripper) else 0.0
            pos = [*st.positions.tolist(), grip]
            vel = [*st.velocities.tolist(), 0.0]
            arm.writer.write(
                ros.JointState(
                    header=header,
                    name=self.wire_names,
                    position=[pos[i] for i in self._order],
                    velocity=[vel[i] for i in self._order],
                    effort=[],
                )
            )
            arm.published += 1
            if arm.unapplied is not None and self._record is not None:
                self._record[arm.unapplied]["applied_stamp"] = [sec, nanosec]
                arm.unapplied = None
        self._ticks += 1
        self._last = now
        self._last_on_command = on_command

    # --- lifecycle ----------------------------------------------------------------------------

    def run(self) -> None:
        """Tick on the clock until `stop()`; command ticks run in the DDS callbacks."""
        with self._lock:
            self._t0 = self._last = time.monotonic()
            while not self._stop:
                wait = self._next_deadline() - time.monotonic()
                if wait > 0:
                    # Bounded: a signal handler's stop() is seen within a period.
                    self._wake.wait(min(wait, self.period_s))
                    continue
                self._tick(time.monotonic(), on_command=False)

    def stop(self) -> None:
        """Stop ticking (safe in a signal handler: no lock taken; `run` sees it in a period)."""
        self._stop = True

    def stats(self) -> dict[str, Any]:
        with self._lock:
            elapsed = time.monotonic() - self._t0
            return {
                "ticks": self._ticks,
                "tick_rate_hz": self._ticks / elapsed if elapsed > 0 else 0.0,
                "joint_names": self.wire_names,
                "robots": {
                    a.robot: {
                        "commands_received": a.received,
                        "commands_rejected": a.rejected,
                        "states_published": a.published,
                        "watchdog_stops": a.watchdog_stops,
                        "watchdog_active": a.watchdog_active,
                        "last_error": a.last_error,
                    }
                    for a in self._arms.values()
                },
                "watchdog_events": list(self.watchdog_events),
            }

    def record(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._record or [])


def _gid(ros: Any, entity: Any) -> Any:
    """The ROS gid of a DDS entity: its 16-byte GUID, as rmw_cyclonedds reports it."""
    return ros.Gid(data=list(entity.guid.bytes))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m interop.dds_driver", description=__doc__)
    parser.add_argument("--robots", default="left_arm,right_arm")
    parser.add_argument("--domain", type=int, default=0, help="DDS domain (ROS_DOMAIN_ID)")
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--command-timeout-s", type=float, default=0.1)
    parser.add_argument("--joint-order", choices=("command", "shuffled"), default="command")
    parser.add_argument("--record", type=Path, help="write decoded commands here on exit")
    args = parser.parse_args(argv)
    if not 0 < args.rate_hz <= 2000 or not args.command_timeout_s > 0:
        parser.error("--rate-hz must be in (0, 2000] and --command-timeout-s > 0")
    if not 0 <= args.domain <= 232:
        parser.error(f"--domain: {args.domain} is not a DDS domain id in [0, 232]")
    robots = tuple(r.strip() for r in args.robots.split(",") if r.strip())
    driver = DdsDriver(
        robots,
        domain=args.domain,
        rate_hz=args.rate_hz,
        command_timeout_s=args.command_timeout_s,
        joint_order=args.joint_order,
        record=args.record is not None,
    )
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: driver.stop())
    print(
        f"dds-driver: ready domain={args.domain} robots={','.join(robots)} "
        f"joints={','.join(driver.wire_names)}",
        flush=True,
    )
    driver.run()
    if args.record is not None:
        args.record.write_text(json.dumps({"commands": driver.record(), **driver.stats()}))
    print(f"dds-driver: stats {json.dumps(driver.stats())}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
