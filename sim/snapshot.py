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
