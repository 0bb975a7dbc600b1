"""Quaternions in `wxyz` order, vectorised over leading axes (numpy only).

Rotations are also written as rotation vectors `r = angle * axis` (3,). A quaternion power
`q ** k` of a unit quaternion with rotation vector `r` is the rotation `k r`.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (the caller has checked that none is zero)."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q: np.ndarray) -> np.ndarray:
    """The representative with w >= 0 (same rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a (x) b."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (angle in [0, pi] times axis) of unit quaternions."""
    q = canonical(normalize(q))
    w = np.clip(q[..., 0], -1.0, 1.0)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # angle / s -> 2 as s -> 0 (w -> 1)
    scale = np.where(s > _EPS, angle / np.where(s > _EPS, s, 1.0), 2.0)
    return xyz * scale[..., None]


def from_rotvec(r: np.ndarray) -> np.ndarray:
    """Unit quaternion of a rotation vector."""
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    # sin(half) / angle -> 1/2 as angle -> 0
    s = np.where(angle > _EPS, np.sin(half) / np.where(angle > _EPS, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half)[..., None], r * s[..., None]], axis=-1)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] in [0, pi] from a to b (= 2 |log(b (x) conj(a))|)."""
    d = np.abs(np.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def rotvec_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors by Rodrigues' formula."""
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)
    safe = np.where(angle > _EPS, angle, 1.0)
    w = r / safe[..., None]
    w = np.where((angle > _EPS)[..., None], w, 0.0)
    c = np.cos(angle)[..., None, None]
    s = np.sin(angle)[..., None, None]
    K = skew(w)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + s * K + (1.0 - c) * (K @ K)


def skew(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    z = np.zeros(w.shape[:-1])
    x, y, zz = np.moveaxis(w, -1, 0)
    return np.stack(
        [
            np.stack([z, -zz, y], axis=-1),
            np.stack([zz, z, -x], axis=-1),
            np.stack([-y, x, z], axis=-1),
        ],
        axis=-2,
    )


def from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return canonical(normalize(np.array(q)))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation vector of the smallest rotation taking direction a to direction b (3,)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < _EPS or nb < _EPS:
        return np.zeros(3)
    a = a / na
    b = b / nb
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.clip(a @ b, -1.0, 1.0))
    angle = np.arctan2(s, c)
    if s < 1e-12:
        if c > 0:
            return np.zeros(3)
        # opposite: any axis perpendicular to a
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return np.pi * perp / np.linalg.norm(perp)
    return axis / s * angle


def rotations_between(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Row-wise `rotation_between` (N, 3) -> (N, 3) rotation vectors."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    na = np.linalg.norm(A, axis=1)
    nb = np.linalg.norm(B, axis=1)
    out = np.zeros_like(A)
    ok = (na >= _EPS) & (nb >= _EPS)
    a = A[ok] / na[ok, None]
    b = B[ok] / nb[ok, None]
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)
    angle = np.arctan2(s, c)
    res = np.zeros_like(a)
    gen = s >= 1e-12
    res[gen] = axis[gen] / s[gen, None] * angle[gen, None]
    for i in np.flatnonzero(~gen):  # parallel or opposite: rare
        res[i] = rotation_between(a[i], b[i])
    out[ok] = res
    return out
