"""What the services return: frozen values, shared by the REST routes and the UI.

Positions are (x, y, z) [m] in the workspace's frame, orientations (w, x, y, z) unit
quaternions, times UNIX seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class Keypoint:
    name: str
    position: Vec3
    wxyz: Quat | None
    source: str
    updated_at: float


@dataclass(frozen=True)
class Workspace:
    """A named set of keypoints of one robot. `revision` grows with every keypoint change."""

    name: str
    robot: str
    frame: str
    keypoints: tuple[Keypoint, ...]
    revision: int
    created_at: float
    updated_at: float

    def keypoint(self, name: str) -> Keypoint | None:
        return next((k for k in self.keypoints if k.name == name), None)

    @property
    def keypoint_names(self) -> tuple[str, ...]:
        return tuple(k.name for k in self.keypoints)


@dataclass(frozen=True)
class MapRecord:
    """A fitted map as stored: its inputs, fit report and quality (JSON-safe mappings).

    `keypoints`: the shared keypoint names it was fitted from, in fitting order.
    `stale`: a keypoint of either workspace changed since the fit (refit to clear).
    """

    id: int
    primary: str
    follower: str
    method: str
    options: Mapping[str, Any]
    keypoints: tuple[str, ...]
    orientation: bool
    report: Mapping[str, Any]
    quality: Mapping[str, Any]
    stale: bool
    primary_revision: int
    follower_revision: int
    created_at: float
    updated_at: float


@dataclass(frozen=True)
class Evaluation:
    """Mapped poses: position (N, 3), wxyz (N, 4) or None, velocity (N, 3) or None,
    jacobian (N, 3, 3) or None."""

    position: np.ndarray
    wxyz: np.ndarray | None = None
    velocity: np.ndarray | None = None
    jacobian: np.ndarray | None = None


@dataclass(frozen=True)
class Pose:
    position: Vec3
    wxyz: Quat | None = None


@dataclass(frozen=True)
class LoopStats:
    rate_hz: float
    tick_p99_ms: float
    deadline_misses: int


@dataclass(frozen=True)
class RobotState:
    """One arm in the teleop state. Without a running loop, `actual`, `joint_positions` and
    `speed_mps` are None and a follower's `target` is the primary target through its map."""

    role: str
    map_id: int | None
    target: Pose | None
    actual: Pose | None
    joint_positions: tuple[float, ...] | None
    speed_mps: float | None
    limited: bool
    workspace: str | None = None
    fault: str | None = None


@dataclass(frozen=True)
class TeleopState:
    engaged: bool
    estop: bool
    fault: str | None
    loop: LoopStats | None
    robots: Mapping[str, RobotState] = field(default_factory=dict)
    primary_target: Pose | None = None
    stamp_s: float = 0.0
    seq: int = 0
