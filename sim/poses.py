"""Small pose helpers: quaternions are wxyz, `T_a_b` maps points from frame b into frame a."""

from __future__ import annotations

import math

import mujoco
import numpy as np


def quat_mul_wxyz(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (4,) wxyz quaternions."""
    # MuJoCo's product: a third of the cost of numpy scalar arithmetic, and this runs several
    # times per control tick.
    out = np.empty(4)
    mujoco.mju_mulQuat(
        out, np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(b, dtype=float)
    )
    return out


def norm3(v: np.ndarray) -> float:
    """Euclidean norm of a small vector (cheaper than np.linalg.norm per call)."""
    return math.sqrt(float(np.dot(v, v)))


def quat_conj_wxyz(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_exp_wxyz(w: np.ndarray) -> np.ndarray:
    """Unit quaternion of the rotation vector w (3,) [rad]."""
    angle = norm3(w)
    if angle < 1e-12:
        return np.array([1.0, 0.5 * w[0], 0.5 * w[1], 0.5 * w[2]]) / np.sqrt(
            1.0 + 0.25 * angle * angle
        )
    axis = w / angle
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_log_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of the unit quaternion q (shortest way round)."""
    q = q if q[0] >= 0 else -q
    s = norm3(q[1:])
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def quat_angle_wxyz(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two orientations [rad]."""
    return float(2.0 * np.arccos(min(1.0, abs(float(np.dot(a, b))))))


def slerp_wxyz(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation from a (t = 0) to b (t = 1), shortest way round."""
    b = b if float(np.dot(a, b)) >= 0 else -b
    delta = quat_log_wxyz(quat_mul_wxyz(b, quat_conj_wxyz(a)))
    out = quat_mul_wxyz(quat_exp_wxyz(t * delta), a)
    return out / norm3(out)


def normalize_wxyz(q: np.ndarray) -> np.ndarray:
    return q / norm3(q)


def mat_to_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) wxyz with w >= 0 (MuJoCo's conversion: scipy's costs
    ~50 us a call, too much at 500 Hz)."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q if q[0] >= 0 else -q


def wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    """(4,) unit wxyz -> (3, 3) rotation matrix."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.ascontiguousarray(q, dtype=float))
    return R.reshape(3, 3)


def transform_point(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """T (4, 4) applied to p (3,) or (N, 3)."""
    return p @ T[:3, :3].T + T[:3, 3]


def transform_wxyz(T: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotate an orientation q (4,) by T's rotation: R_T * R_q."""
    return rotate_wxyz(mat_to_wxyz(T[:3, :3]), q)


def rotate_wxyz(r: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Orientation q (4,) rotated by the rotation r (4,), both wxyz: r * q, normalised."""
    return normalize_wxyz(quat_mul_wxyz(r, q))
