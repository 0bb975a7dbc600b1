"""The MCAP channels of an episode: names, JSON schemas (Foxglove opens them), and the
encoding of one `LoopSnapshot` into messages.

Every channel but `/events` gets one message per loop tick; each message carries the tick's
`seq`, so a reader joins channels by it. Pose channels use Foxglove's `foxglove.PoseInFrame`
schema (the 3D panel draws them); the rest are replica's own JSON schemas. NaN is written as
null (JSON has no NaN).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

_NUM = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": _NUM}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_POSE = {
    "type": "object",
    "properties": {
        "position": {
            "type": "object",
            "properties": {k: {"type": "number"} for k in "xyz"},
        },
        "orientation": {
            "type": "object",
            "properties": {k: {"type": "number"} for k in "xyzw"},
        },
    },
}


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": {"timestamp": _TIME, "seq": {"type": "integer"}, **props},
    }


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _schema(
        "foxglove.PoseInFrame", {"frame_id": {"type": "string"}, "pose": _POSE}
    ),
    "replica.PrimaryTarget": _schema(
        "replica.PrimaryTarget",
        {
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "source": {"type": ["string", "null"]},
            "received": _TIME,
        },
    ),
    "replica.JointState": _schema(
        "replica.JointState",
        {
            "name": {"type": "array", "items": {"type": "string"}},
            "position": _VEC,
            "velocity": _VEC,
        },
    ),
    "replica.JointCommand": _schema("replica.JointCommand", {"velocity": _VEC}),
    "replica.MapState": _schema(
        "replica.MapState", {"map_id": {"type": ["string", "integer", "null"]}, "blend": _NUM}
    ),
    "replica.Gripper": _schema("replica.Gripper", {"command": _NUM, "state": _NUM}),
    "replica.LoopStatus": _schema(
        "replica.LoopStatus",
        {
            "loop_time_s": _NUM,
            "engaged": {"type": "boolean"},
            "estop": {"type": "boolean"},
            "fault": {"type": ["string", "null"]},
            "rate_hz": _NUM,
            "deadline_misses": {"type": "integer"},
            "speed_scale": _NUM,
            "limited_by": {"type": ["string", "null"]},
        },
    ),
    "replica.Event": _schema(
        "replica.Event",
        {
            "kind": {"enum": ["clutch", "estop", "fault", "map", "arm_fault"]},
            "robot": {"type": ["string", "null"]},
            "value": {},
            "message": {"type": ["string", "null"]},
        },
    ),
}

# per-arm channel suffix -> schema name
ARM_CHANNELS: dict[str, str] = {
    "joint_states": "replica.JointState",
    "joint_command": "replica.JointCommand",
    "target_pose": "foxglove.PoseInFrame",
    "tcp_pose": "foxglove.PoseInFrame",
    "map": "replica.MapState",
    "gripper": "replica.Gripper",
}
# cell-wide channel -> schema name
CELL_CHANNELS: dict[str, str] = {
    "/primary_target": "replica.PrimaryTarget",
    "/loop": "replica.LoopStatus",
    "/events": "replica.Event",
}
EVENTS = "/events"


def arm_topic(robot: str, suffix: str) -> str:
    return f"/{robot}/{suffix}"


def topics(robots: Iterable[str]) -> dict[str, str]:
    """topic -> schema name of an episode recording `robots`."""
    out = dict(CELL_CHANNELS)
    for robot in robots:
        for suffix, schema in ARM_CHANNELS.items():
            out[arm_topic(robot, suffix)] = schema
    return out


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name]).encode()


@dataclass(frozen=True)
class Message:
    topic: str
    log_time_ns: int
    data: bytes


def _f(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _vec(a: Any) -> list[float | None] | None:
    if a is None:
        return None
    # The common case in C: a finite sum means every element is finite (our values are far
    # below overflow); only then is the list written as it is.
    if math.isfinite(sum(a)):
        return a
    return [v if math.isfinite(v) else None for v in (float(x) for x in a)]


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(position: Any, wxyz: Any) -> dict[str, Any] | None:
    if position is None or wxyz is None:
        return None
    return {
        "position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
        "orientation": {
            "w": float(wxyz[0]),
            "x": float(wxyz[1]),
            "y": float(wxyz[2]),
            "z": float(wxyz[3]),
        },
    }


# One encoder for every message: json.dumps with options builds a new one per call.
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def _dump(obj: dict[str, Any]) -> bytes:
    return _ENCODE(obj).encode()


def pack(snap: Any, robots: tuple[str, ...]) -> tuple[Any, ...]:
    """The values of one snapshot the channels need, as plain Python (cheap to pickle)."""
    arms = []
    for robot in robots:
        rs = snap.robots.get(robot)
        if rs is None:
            arms.append(None)
            continue
        arms.append(
            (
                _list(rs.joint_positions),
                _list(getattr(rs, "joint_velocities", None)),
                _list(getattr(rs, "command_velocities", None)),
                _list(rs.target_position),
                _list(rs.target_wxyz),
                _list(rs.actual_position),
                _list(rs.actual_wxyz),
                rs.map_id,
                float(rs.map_blend),
                float(getattr(rs, "gripper_command", float("nan"))),
                float(rs.gripper),
                rs.fault,
            )
        )
    return (
        int(snap.seq),
        float(snap.stamp_s),
        float(snap.loop_time_s),
        bool(snap.engaged),
        bool(snap.estop),
        snap.fault,
        float(snap.rate_hz),
        int(snap.deadline_misses),
        float(snap.speed_scale),
        snap.limited_by,
        snap.primary,
        _list(getattr(snap, "operator_position", None)),
        _list(getattr(snap, "operator_wxyz", None)),
        getattr(snap, "operator_source", None),
        float(getattr(snap, "operator_stamp_s", float("nan"))),
        tuple(arms),
    )


def _list(a: Any) -> list[float] | None:
    return None if a is None else a.tolist()


class SnapshotEncoder:
    """Turns packed snapshots (`pack`) into messages for `robots`; remembers the last state to
    emit `/events` on changes only. `clock_offset_s`: added to the snapshots' monotonic stamps
    to get UNIX time (MCAP log times)."""

    def __init__(self, robots: Iterable[str], clock_offset_s: float) -> None:
        self.robots = tuple(robots)
        self.offset_s = clock_offset_s
        self._last: dict[str, Any] = {}

    def encode(self, packed: tuple[Any, ...]) -> Iterator[Message]:
        (
            seq,
            stamp_s,
            loop_time_s,
            engaged,
            estop,
            fault,
            rate_hz,
            misses,
            scale,
            limited_by,
            primary,
            op_p,
            op_q,
            op_source,
            op_stamp,
            arms,
        ) = packed
        ns = round((stamp_s + self.offset_s) * 1e9)
        stamp = _time(ns)
        yield Message(
            "/loop",
            ns,
            _dump(
                {
                    "timestamp": stamp,
                    "seq": seq,
                    "loop_time_s": _f(loop_time_s),
                    "engaged": engaged,
                    "estop": estop,
                    "fault": fault,
                    "rate_hz": _f(rate_hz),
                    "deadline_misses": misses,
                    "speed_scale": _f(scale),
                    "limited_by": limited_by,
                }
            ),
        )
        yield Message(
            "/primary_target",
            ns,
            _dump(
                {
                    "timestamp": stamp,
                    "seq": seq,
                    "frame_id": f"{primary}/workspace",
                    "pose": _pose(op_p, op_q),
                    "source": op_source,
                    "received": None
                    if not math.isfinite(op_stamp)
                    else _time(round(op_stamp * 1e9)),
                }
            ),
        )
        events: dict[str, Any] = {"clutch": engaged, "estop": estop, "fault": fault}
        for robot, arm in zip(self.robots, arms, strict=True):
            if arm is None:
                continue
            q, qd, cmd, tp, tq, ap, aq, map_id, blend, grip_cmd, grip, arm_fault = arm
            events[f"map:{robot}"] = map_id
            events[f"arm_fault:{robot}"] = arm_fault
            frame = f"{robot}/workspace"
            yield Message(
                f"/{robot}/joint_states",
                ns,
                _dump(
                    {
                        "timestamp": stamp,
                        "seq": seq,
                        "name": [],
                        "position": _vec(q),
                        "velocity": _vec(qd),
                    }
                ),
            )
            yield Message(
                f"/{robot}/joint_command",
                ns,
                _dump({"timestamp": stamp, "seq": seq, "velocity": _vec(cmd)}),
            )
            yield Message(
                f"/{robot}/target_pose",
                ns,
                _dump({"timestamp": stamp, "seq": seq, "frame_id": frame, "pose": _pose(tp, tq)}),
            )
            yield Message(
                f"/{robot}/tcp_pose",
                ns,
                _dump({"timestamp": stamp, "seq": seq, "frame_id": frame, "pose": _pose(ap, aq)}),
            )
            yield Message(
                f"/{robot}/map",
                ns,
                _dump({"timestamp": stamp, "seq": seq, "map_id": map_id, "blend": _f(blend)}),
            )
            yield Message(
                f"/{robot}/gripper",
                ns,
                _dump({"timestamp": stamp, "seq": seq, "command": _f(grip_cmd), "state": _f(grip)}),
            )
        yield from self._events(events, ns, stamp, seq)

    def _events(
        self, now: dict[str, Any], ns: int, stamp: dict[str, int], seq: int
    ) -> Iterator[Message]:
        for key, value in now.items():
            if key in self._last and self._last[key] == value:
                continue
            first = key not in self._last
            self._last[key] = value
            if first and not value:
                continue  # nothing to say about a quiet start
            kind, _, robot = key.partition(":")
            message = value if isinstance(value, str) else None
            yield Message(
                EVENTS,
                ns,
                _dump(
                    {
                        "timestamp": stamp,
                        "seq": seq,
                        "kind": kind,
                        "robot": robot or None,
                        "value": value,
                        "message": message,
                    }
                ),
            )
