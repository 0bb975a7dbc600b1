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

    target_position (3,) [m], target_wxyz (4,): the pose the arm is driven to (after map,
    blending and clamping; NaN before any target). actual_position (3,), actual_wxyz (4,): the
    measured tcp pose. joint_positions (6,) [rad]. speed_mps: measured tcp speed. limited: the
    speed limiter scaled this tick's command. tracking_error_m: |target - actual| (NaN without a
    target). fault: None, or why this arm's target was changed or refused. commanded_mps: tcp
    speed of the command sent this tick. gripper: measured closure in [0, 1] (NaN if unknown).
    """

    role: str
    map_id: str | None
    target_position: np.ndarray
    target_wxyz: np.ndarray
    actual_position: np.ndarray
    actual_wxyz: np.ndarray
    joint_positions: np.ndarray
    speed_mps: float
    limited: bool
    tracking_error_m: float
    fault: str | None = None
    commanded_mps: float = 0.0
    gripper: float = float("nan")
    map_blend: float = 1.0
    """Progress of a map switch (1: the active map alone)."""


@dataclass(frozen=True)
class LoopSnapshot:
    """The whole loop at one tick.

    engaged: the clutch is engaged (arms track their targets). estop: e-stop latched. fault:
    None or why the arms are stopped (watchdog, backend, e-stop). rate_hz: measured tick rate.
    tick_p99_ms: 99th percentile tick compute time over the stats window. deadline_misses:
    ticks that ended after their deadline since start. stamp_s: time.monotonic() of the tick.
    seq: tick number. speed_scale: factor the limiter applied to every command this tick.
    limited_by: None or which limit bound (e.g. "right_arm tcp speed 0.41 m/s > 0.25").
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
    tick_p50_ms: float = float("nan")
    running: bool = False
    feedforward: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", MappingProxyType(dict(self.robots)))

    @property
    def primary(self) -> str:
        """Name of the primary arm."""
        return next(name for name, r in self.robots.items() if r.role == "primary")
