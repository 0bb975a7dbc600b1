"""Immutable state the control loop publishes every tick (read from any thread).

Arrays are read-only copies; every pose is in the robot's own workspace frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np


def frozen_array(a: np.ndarray) -> np.ndarray:
    """A read-only float copy of a."""
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class RobotSnapshot:
    """One arm at one tick.

    target_position (3,) [m], target_wxyz (4,): the arm's target (after map, blending and
    clamping; while disengaged, where the operator's target maps to), None before any target.
    actual_position (3,), actual_wxyz (4,): the measured tcp pose (None if the state could not
    be read). joint_positions (6,) [rad] or None. speed_mps: measured tcp speed. limited: the
    speed limiter scaled this tick's command. tracking_error_m: |target - actual| [m] or None.
    fault: None, or why this arm's target was changed (e.g. clamped to the box). commanded_mps:
    tcp speed of the command sent this tick. gripper: measured closure in [0, 1] (NaN if
    unknown). tracking: the arm is being driven to its target this tick.
    """

    role: str
    map_id: str | None
    target_position: np.ndarray | None
    target_wxyz: np.ndarray | None
    actual_position: np.ndarray | None
    actual_wxyz: np.ndarray | None
    joint_positions: np.ndarray | None
    speed_mps: float
    limited: bool
    tracking_error_m: float | None
    fault: str | None = None
    commanded_mps: float = 0.0
    gripper: float = float("nan")
    map_blend: float = 1.0
    """Progress of a map switch (1: the active map alone)."""
    tracking: bool = False
    joint_velocities: np.ndarray | None = None
    """(6,) measured joint velocities [rad/s], None if the state could not be read."""
    command_velocities: np.ndarray | None = None
    """(6,) joint velocities commanded this tick [rad/s] (None on a fault tick)."""
    gripper_command: float = float("nan")
    """Last gripper closure commanded in [0, 1] (NaN before the first command)."""


@dataclass(frozen=True)
class LoopSnapshot:
    """The whole loop at one tick.

    engaged: the clutch is engaged (arms track their targets). estop: e-stop latched. fault:
    None or why the arms are stopped (watchdog, backend, e-stop). rate_hz: measured tick rate.
    tick_p99_ms: 99th percentile tick compute time over the stats window. deadline_misses:
    ticks that ended after their deadline since start. stamp_s: time.monotonic() of the tick.
    seq: ticks run so far (this one included). loop_time_s: the loop clock when this tick read
    the arms' state (`(seq - 1) * dt`). speed_scale: factor the limiter applied to every
    command this tick. limited_by: None or which limit bound (e.g. "right_arm tcp speed 0.41
    m/s > 0.25 m/s").
    """

    engaged: bool
    estop: bool
    fault: str | None
    rate_hz: float
    tick_p99_ms: float
    deadline_misses: int
    stamp_s: float
    seq: int
    robots: Mapping[str, RobotSnapshot] = field(default_factory=dict)
    loop_time_s: float = 0.0
    speed_scale: float = 1.0
    limited_by: str | None = None
    tick_p50_ms: float = 0.0
    last_tick_ms: float = 0.0
    """Compute time of the previous tick [ms]."""
    running: bool = False
    feedforward: bool = True
    operator_position: np.ndarray | None = None
    """(3,) the operator's primary target as last received (before blends), or None."""
    operator_wxyz: np.ndarray | None = None
    operator_source: str | None = None
    """Who set the operator's target (e.g. "api", "ui"), None before the first."""
    operator_stamp_s: float = float("nan")
    """time.time() when the operator's target was received (NaN before the first)."""
    fault_code: str | None = None
    """Name of the `sim.Fault` behind `fault` (`"WATCHDOG"`, ...), None without a fault."""
    target_seq: int = -1
    """Sequence number of the primary target this tick acted on (-1: none yet)."""
    target_stamp_s: float = float("nan")
    """The sender's stamp of that target (`time.time()` where it was made) [s]."""
    target_received_s: float = float("nan")
    """When the runner received that target (its own clock) [s]."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", MappingProxyType(dict(self.robots)))

    @property
    def primary(self) -> str:
        """Name of the primary arm."""
        return next(name for name, r in self.robots.items() if r.role == "primary")


def _list(a: np.ndarray | None) -> list[float] | None:
    return None if a is None else [float(v) for v in a]


def _num(x: float) -> float | None:
    """JSON has no NaN: None stands for it."""
    return None if x != x else float(x)


_ROBOT_ARRAYS = (
    "target_position",
    "target_wxyz",
    "actual_position",
    "actual_wxyz",
    "joint_positions",
    "joint_velocities",
    "command_velocities",
)


def snapshot_to_dict(snap: LoopSnapshot) -> dict[str, object]:
    """A JSON-ready dict of `snap` (arrays as lists, NaN as None); `snapshot_from_dict` inverts
    it. The controller's state payload (docs/controller.md)."""
    robots = {}
    for name, r in snap.robots.items():
        d: dict[str, object] = {k: _list(getattr(r, k)) for k in _ROBOT_ARRAYS}
        d.update(
            role=r.role,
            map_id=r.map_id,
            speed_mps=float(r.speed_mps),
            limited=bool(r.limited),
            tracking_error_m=r.tracking_error_m,
            fault=r.fault,
            commanded_mps=float(r.commanded_mps),
            gripper=_num(r.gripper),
            map_blend=float(r.map_blend),
            tracking=bool(r.tracking),
            gripper_command=_num(r.gripper_command),
        )
        robots[name] = d
    return {
        "engaged": snap.engaged,
        "estop": snap.estop,
        "fault": snap.fault,
        "fault_code": snap.fault_code,
        "rate_hz": float(snap.rate_hz),
        "tick_p50_ms": _num(snap.tick_p50_ms),
        "tick_p99_ms": _num(snap.tick_p99_ms),
        "deadline_misses": int(snap.deadline_misses),
        "stamp_s": float(snap.stamp_s),
        "seq": int(snap.seq),
        "loop_time_s": float(snap.loop_time_s),
        "speed_scale": float(snap.speed_scale),
        "limited_by": snap.limited_by,
        "last_tick_ms": float(snap.last_tick_ms),
        "running": bool(snap.running),
        "feedforward": bool(snap.feedforward),
        "target_seq": int(snap.target_seq),
        "target_stamp_s": _num(snap.target_stamp_s),
        "target_received_s": _num(snap.target_received_s),
        "operator_position": _list(snap.operator_position),
        "operator_wxyz": _list(snap.operator_wxyz),
        "operator_source": snap.operator_source,
        "operator_stamp_s": _num(snap.operator_stamp_s),
        "robots": robots,
    }


def _arr(v: object) -> np.ndarray | None:
    return None if v is None else frozen_array(np.asarray(v, dtype=float))


def _nan(v: object) -> float:
    return float("nan") if v is None else float(v)  # type: ignore[arg-type]


def snapshot_from_dict(d: Mapping[str, object]) -> LoopSnapshot:
    """The `LoopSnapshot` of a `snapshot_to_dict` dict (KeyError/TypeError on a bad one)."""
    robots = {}
    for name, r in dict(d["robots"]).items():  # type: ignore[call-overload]
        robots[str(name)] = RobotSnapshot(
            role=str(r["role"]),
            map_id=r.get("map_id"),
            **{k: _arr(r.get(k)) for k in _ROBOT_ARRAYS},
            speed_mps=float(r.get("speed_mps") or 0.0),
            limited=bool(r.get("limited")),
            tracking_error_m=r.get("tracking_error_m"),
            fault=r.get("fault"),
            commanded_mps=float(r.get("commanded_mps") or 0.0),
            gripper=_nan(r.get("gripper")),
            map_blend=float(r.get("map_blend", 1.0)),
            tracking=bool(r.get("tracking")),
            gripper_command=_nan(r.get("gripper_command")),
        )
    return LoopSnapshot(
        engaged=bool(d["engaged"]),
        estop=bool(d["estop"]),
        fault=d.get("fault"),  # type: ignore[arg-type]
        rate_hz=float(d.get("rate_hz") or 0.0),  # type: ignore[arg-type]
        tick_p99_ms=_nan(d.get("tick_p99_ms")),
        deadline_misses=int(d.get("deadline_misses") or 0),  # type: ignore[call-overload]
        stamp_s=float(d.get("stamp_s") or 0.0),  # type: ignore[arg-type]
        seq=int(d.get("seq") or 0),  # type: ignore[call-overload]
        robots=robots,
        loop_time_s=float(d.get("loop_time_s") or 0.0),  # type: ignore[arg-type]
        speed_scale=float(d.get("speed_scale", 1.0)),  # type: ignore[arg-type]
        limited_by=d.get("limited_by"),  # type: ignore[arg-type]
        tick_p50_ms=_nan(d.get("tick_p50_ms")),
        last_tick_ms=float(d.get("last_tick_ms") or 0.0),  # type: ignore[arg-type]
        running=bool(d.get("running")),
        feedforward=bool(d.get("feedforward", True)),
        fault_code=d.get("fault_code"),  # type: ignore[arg-type]
        target_seq=int(d.get("target_seq", -1)),  # type: ignore[call-overload]
        target_stamp_s=_nan(d.get("target_stamp_s")),
        target_received_s=_nan(d.get("target_received_s")),
        operator_position=_arr(d.get("operator_position")),
        operator_wxyz=_arr(d.get("operator_wxyz")),
        operator_source=d.get("operator_source"),  # type: ignore[arg-type]
        operator_stamp_s=_nan(d.get("operator_stamp_s")),
    )
