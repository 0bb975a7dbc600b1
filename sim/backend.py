"""The `RobotBackend` interface: what the control loop needs from a set of arms.

One interface for the in-process MuJoCo twin and for real arms over Zenoh, so the same
controller code drives both. Joint vectors follow `joint_names` order (UR order by default:
shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class JointState:
    """One arm's measured joint state.

    positions, velocities: (n,) [rad], [rad/s], in `names` order.
    stamp_s: time.monotonic() at which this state was measured or received [s].
    seq: increasing sequence number of the state message (gaps are detectable).
    gripper: gripper closure in [0, 1] (0 open, 1 closed), NaN when unknown.
    """

    robot: str
    names: tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray
    stamp_s: float
    seq: int
    gripper: float = float("nan")


@runtime_checkable
class RobotBackend(Protocol):
    """A set of arms that takes joint velocity commands and reports joint states."""

    @property
    def robots(self) -> tuple[str, ...]:
        """Names of the arms this backend drives."""
        ...

    def joint_names(self, robot: str) -> tuple[str, ...]:
        """Joint names of `robot`, in command order."""
        ...

    def read_state(self, robot: str) -> JointState:
        """Latest joint state of `robot` (raises BackendError for an unknown robot)."""
        ...

    def send_joint_velocities(self, robot: str, velocities: np.ndarray) -> None:
        """Command joint velocities (n,) [rad/s]; checks the length before sending."""
        ...

    def send_gripper(self, robot: str, closure: float) -> None:
        """Command the gripper: closure in [0, 1] (0 open, 1 closed)."""
        ...

    def step(self, dt_s: float) -> None:
        """Advance by dt_s: integrates physics for a twin, no-op for real arms."""
        ...

    def close(self) -> None:
        """Stop every arm and release resources. Idempotent."""
        ...
