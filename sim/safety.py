"""Safety pieces of the loop: target checks, the smooth speed limiter, blending weights."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.errors import TargetError
from sim.poses import norm3, transform_point

# Flange of the UR sits this far behind the tcp along the tool axis [m] (gripper length).
FLANGE_BEHIND_TCP_M = 0.15
SHOULDER_HEIGHT_M = 0.1625


def check_pose(position: object, wxyz: object) -> tuple[np.ndarray, np.ndarray]:
    """Validate a target pose: (3,) finite position, (4,) finite unit wxyz (normalised when its
    norm is within 1e-3 of 1). Raises TargetError naming the field."""
    try:
        p = np.asarray(position, dtype=float)
        q = np.asarray(wxyz, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TargetError(f"target: position and wxyz must be numbers ({exc})") from None
    if p.shape != (3,):
        raise TargetError(f"position: must have shape (3,), got {p.shape}")
    if q.shape != (4,):
        raise TargetError(f"wxyz: must have shape (4,), got {q.shape}")
    if not np.isfinite(p).all():
        raise TargetError(f"position: must be finite, got {p.tolist()}")
    if not np.isfinite(q).all():
        raise TargetError(f"wxyz: must be finite, got {q.tolist()}")
    norm = norm3(q)
    if abs(norm - 1.0) > 1e-3:
        raise TargetError(f"wxyz: must be a unit quaternion, its norm is {norm:.6g}")
    return p.copy(), q / norm


@dataclass(frozen=True)
class Workspace:
    """Where an arm's targets may lie, in its workspace frame: an axis-aligned box, and a
    sphere of radius reach_m about the shoulder that the target's flange must stay in."""

    lo: np.ndarray
    hi: np.ndarray
    shoulder: np.ndarray
    reach_m: float

    def flange(self, p: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
        w, x, y, z = (float(v) for v in wxyz)
        tool_z = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        return p - FLANGE_BEHIND_TCP_M * tool_z

    def violation(self, p: np.ndarray, wxyz: np.ndarray) -> str | None:
        """Why the pose is not allowed, or None."""
        if (p < self.lo).any() or (p > self.hi).any():
            return (
                f"position {np.round(p, 4).tolist()} is outside the workspace box "
                f"{self.lo.tolist()}..{self.hi.tolist()} m"
            )
        d = norm3(self.flange(p, wxyz) - self.shoulder)
        if d > self.reach_m:
            return (
                f"position {np.round(p, 4).tolist()} is out of reach ({d:.3f} m > {self.reach_m} m)"
            )
        return None

    def clamp(self, p: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
        """The nearest allowed position (box, then reach sphere, then box again)."""
        out = np.clip(p, self.lo, self.hi)
        flange = self.flange(out, wxyz)
        offset = out - flange
        d = flange - self.shoulder
        n = norm3(d)
        if n > self.reach_m:
            out = self.shoulder + d * (self.reach_m * (1 - 1e-9) / n) + offset
            out = np.clip(out, self.lo, self.hi)
        return out


def smoothstep(x: float) -> float:
    """Minimum-jerk blend weight: 0 at x <= 0, 1 at x >= 1, zero slope at both ends."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def smoothstep_rate(x: float) -> float:
    """d smoothstep / dx."""
    if x <= 0.0 or x >= 1.0:
        return 0.0
    return 30.0 * x * x * (1.0 - x) * (1.0 - x)


class SpeedLimiter:
    """One scale factor for every arm's command, so replication stays in step.

    The factor that just meets every limit is applied at once when it is below the current one
    (the scaled command then follows `min(|v|, limit)`, continuous in the command), and returns
    back to 1 linearly over `release_s` when the limits allow it.
    """

    def __init__(self, max_speed_mps: float, max_joint_speed_rps: float, release_s: float) -> None:
        self.max_speed_mps = max_speed_mps
        self.max_joint_speed_rps = max_joint_speed_rps
        self.release_s = release_s
        self.scale = 1.0

    def reset(self) -> None:
        self.scale = 1.0

    def update(
        self, tcp_speed_mps: dict[str, float], joint_speed_rps: dict[str, float], dt_s: float
    ) -> tuple[float, str | None]:
        """The scale for this tick and what bound it (None when nothing did)."""
        needed = 1.0
        reason = None
        for robot, v in tcp_speed_mps.items():
            if v * needed > self.max_speed_mps:
                needed = self.max_speed_mps / v
                reason = f"{robot} tcp speed {v:.3f} m/s > {self.max_speed_mps} m/s"
        for robot, w in joint_speed_rps.items():
            if w * needed > self.max_joint_speed_rps:
                needed = self.max_joint_speed_rps / w
                reason = f"{robot} joint speed {w:.3f} rad/s > {self.max_joint_speed_rps} rad/s"
        released = min(1.0, self.scale + dt_s / self.release_s)
        self.scale = min(needed, released)
        if self.scale >= 1.0 - 1e-9:
            self.scale = 1.0
            return 1.0, None
        if reason is None:
            reason = "releasing after a limit"
        return self.scale, reason


def arm_workspace(arm: Any, cfg: Any) -> Workspace:
    """The box, reach and shoulder an arm's targets are held to, in its workspace frame: the
    cell's own values where it gives them, else the loop's defaults (the one rule the loop,
    the controller's clients and a replay share). `arm`: a `sim.config.ArmConfig`; `cfg`:
    anything with `workspace_lo_m`, `workspace_hi_m` and `reach_m` (a LoopConfig)."""
    box = arm.box_or(cfg.workspace_lo_m, cfg.workspace_hi_m)
    reach_m = cfg.reach_m if arm.reach_m is None else min(cfg.reach_m, arm.reach_m)
    height = arm.shoulder_m or SHOULDER_HEIGHT_M
    shoulder = transform_point(arm.T_workspace_base, np.array([0.0, 0.0, height]))
    return Workspace(
        lo=np.array(box.lo_m), hi=np.array(box.hi_m), shoulder=shoulder, reach_m=reach_m
    )
