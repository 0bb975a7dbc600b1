"""ROS 2 message payloads as zenoh-bridge-ros2dds carries them: CDR bytes with their header.

The bridge forwards a DDS sample's serialized payload unchanged: a 4-byte encapsulation header
(`00 01 00 00`, CDR little endian) followed by the XCDR1 body. Serialisation goes through the
`rosbags` typestore, which produces the same bytes as the ROS 2 rmw layers, never hand-packed
structs.

Messages used:
- `std_msgs/msg/Float64MultiArray`: velocity commands of the UR driver's
  `forward_velocity_controller` (a `JointGroupVelocityController`), and gripper commands.
- `sensor_msgs/msg/JointState`: measured joint states of `joint_state_broadcaster`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from sim.errors import BackendError

FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_STATE = "sensor_msgs/msg/JointState"

# Smallest well-formed payloads: header + empty sequences. Anything shorter is truncated.
_MIN_FLOAT64_MULTI_ARRAY_BYTES = 4 + 12
_MIN_JOINT_STATE_BYTES = 4 + 8 + 4 + 16


class CdrError(BackendError, ValueError):
    """A payload is not a valid CDR encoding of the expected message (truncated, garbage)."""


@dataclass(frozen=True)
class RosJointState:
    """A decoded `sensor_msgs/msg/JointState`.

    names: joint names as sent (match by name, never by position).
    positions, velocities, efforts: (n,) or (0,) when the sender left them empty.
    stamp_s: header stamp (sec + nanosec * 1e-9) [s] on the sender's clock.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray
    efforts: np.ndarray
    stamp_s: float
    frame_id: str = ""


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Humble typestore of rosbags (built once, on first use)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def encode_float64_array(values: Sequence[float] | np.ndarray) -> bytes:
    """CDR bytes of a `Float64MultiArray` with an empty layout and `data = values` (n,)."""
    ts = typestore()
    data = np.asarray(values, dtype=np.float64).reshape(-1)
    msg = ts.types[FLOAT64_MULTI_ARRAY](
        layout=ts.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
        data=data,
    )
    return bytes(ts.serialize_cdr(msg, FLOAT64_MULTI_ARRAY))


def decode_float64_array(payload: bytes | bytearray | memoryview) -> np.ndarray:
    """`data` (n,) of a CDR `Float64MultiArray`; raises CdrError on a malformed payload."""
    raw = _checked(payload, _MIN_FLOAT64_MULTI_ARRAY_BYTES, FLOAT64_MULTI_ARRAY)
    try:
        msg = typestore().deserialize_cdr(raw, FLOAT64_MULTI_ARRAY)
    except Exception as exc:  # rosbags raises struct/index/unicode errors on garbage
        raise CdrError(f"{FLOAT64_MULTI_ARRAY}: malformed payload ({exc})") from None
    return np.array(msg.data, dtype=np.float64)


def encode_joint_state(
    names: Sequence[str],
    positions: Sequence[float] | np.ndarray,
    velocities: Sequence[float] | np.ndarray = (),
    efforts: Sequence[float] | np.ndarray = (),
    *,
    stamp_s: float = 0.0,
    frame_id: str = "",
) -> bytes:
    """CDR bytes of a `sensor_msgs/msg/JointState` (positions etc. (n,) in `names` order)."""
    ts = typestore()
    sec = int(np.floor(stamp_s))
    nanosec = min(round((stamp_s - sec) * 1e9), 999_999_999)
    header = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
        frame_id=frame_id,
    )
    msg = ts.types[JOINT_STATE](
        header=header,
        name=list(names),
        position=np.asarray(positions, dtype=np.float64).reshape(-1),
        velocity=np.asarray(velocities, dtype=np.float64).reshape(-1),
        effort=np.asarray(efforts, dtype=np.float64).reshape(-1),
    )
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def decode_joint_state(payload: bytes | bytearray | memoryview) -> RosJointState:
    """Decode a CDR `JointState`; raises CdrError on a malformed or inconsistent payload."""
    raw = _checked(payload, _MIN_JOINT_STATE_BYTES, JOINT_STATE)
    try:
        msg = typestore().deserialize_cdr(raw, JOINT_STATE)
    except Exception as exc:  # rosbags raises struct/index/unicode errors on garbage
        raise CdrError(f"{JOINT_STATE}: malformed payload ({exc})") from None
    names = tuple(msg.name)
    positions = np.array(msg.position, dtype=np.float64)
    velocities = np.array(msg.velocity, dtype=np.float64)
    efforts = np.array(msg.effort, dtype=np.float64)
    n = len(names)
    if len(positions) != n:
        raise CdrError(f"{JOINT_STATE}: {n} names but {len(positions)} positions")
    for field, arr in (("velocity", velocities), ("effort", efforts)):
        if len(arr) not in (0, n):
            raise CdrError(f"{JOINT_STATE}: {n} names but {len(arr)} values in {field}")
    stamp_s = float(msg.header.stamp.sec) + float(msg.header.stamp.nanosec) * 1e-9
    return RosJointState(names, positions, velocities, efforts, stamp_s, msg.header.frame_id)


def _checked(payload: bytes | bytearray | memoryview, min_bytes: int, msgtype: str) -> bytes:
    raw = bytes(payload)
    if len(raw) < min_bytes:
        raise CdrError(f"{msgtype}: truncated payload ({len(raw)} bytes, need >= {min_bytes})")
    if raw[0] != 0 or raw[1] not in (0, 1):
        raise CdrError(
            f"{msgtype}: unknown CDR encapsulation header {raw[:4].hex()} (want 0000 or 0001)"
        )
    return raw
