"""What the operator UI needs from the rest of replica, as Protocols.

`server/ui_wiring.py` adapts the server's service objects to these, so the UI acts through
the very same paths as the REST routes and `web` never imports `server`. Every method may
raise a `mapping.errors.ReplicaError` (bad target, map refused, ...): the UI shows its
message to the operator and keeps running.

Frames: positions and quaternions (wxyz) are in each arm's workspace frame, like the loop's
snapshots.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from sim import LoopSnapshot


@runtime_checkable
class MapLike(Protocol):
    """A fitted map: the two evaluations the UI draws (see `mapping.Map`)."""

    def position(self, p: np.ndarray) -> np.ndarray:
        """Mapped points: (3,) -> (3,), (N, 3) -> (N, 3) [m]."""
        ...

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        """Jacobians: (3,) -> (3, 3), (N, 3) -> (N, 3, 3)."""
        ...


@dataclass(frozen=True)
class ActiveMap:
    """The map a follower currently runs, with what the operator is shown about it.

    report: a `mapping.FitReport` (fields read: method, error_mean_m, error_max_m,
        iterations, converged, fit_s), or None when unknown.
    quality: a `mapping.Quality` over the workspace box (max_gradient, min_det, folds), or
        None when not computed.
    """

    follower: str
    method: str
    map: MapLike
    map_id: Any = None
    report: Any = None
    quality: Any = None


@runtime_checkable
class TeleopPort(Protocol):
    """Drive the primary target and the loop's state (the REST `/teleop` path)."""

    def snapshot(self) -> LoopSnapshot:
        """The loop's latest immutable snapshot (cheap; called ~30 times a second)."""
        ...

    def set_primary_target(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Move the primary target: position (3,) [m], wxyz (4,), primary workspace frame."""
        ...

    def operator_target(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last primary target the operator set from any source (UI, REST, stream):
        (position (3,), wxyz (4,)), or None before the first. Unlike the snapshot's primary
        target it is not blended, so the gizmo sits where the operator put it."""
        ...

    def engage(self) -> None: ...

    def disengage(self) -> None: ...

    def estop(self) -> None:
        """Stop every arm now; must work from any state."""
        ...

    def reset(self) -> None:
        """Clear e-stop / faults (the twin returns home)."""
        ...

    def set_gripper(self, robot: str, closure: float) -> None:
        """closure in [0, 1] (0 open, 1 closed)."""
        ...

    def yield_to_loop(self) -> None:
        """Return once the control loop's thread is neither ticking nor about to (see
        `sim.ControlLoop.yield_to_ticks`; at once when no loop thread runs). The UI calls it
        between the pieces of its posing work so that it never delays a tick."""
        ...


@runtime_checkable
class MapPort(Protocol):
    """Fit and switch follower maps (the REST `/maps` path)."""

    def methods(self) -> tuple[str, ...]:
        """Method names a refit accepts (a subset of `mapping.METHODS`)."""
        ...

    def active(self, follower: str) -> ActiveMap | None:
        """The follower's running map, or None when it has none."""
        ...

    def refit(self, follower: str, method: str) -> ActiveMap:
        """Fit `method` on the follower's keypoints and switch the loop to it (blended)."""
        ...
