"""Compositions of RBF steps (eqs. (2)-(5)): the maps of DIFF, R-DIFF and TA-DIFF.

A `StepMap` is `Phi_J o ... o Phi_1 o A`, where `A` is an optional prefix (TA-DIFF's twisted
affine transformation; the identity for DIFF and R-DIFF) and each step is one of

- translation (DIFF, eq. (4)):  `p -> p + k(p) v`
- rotation (R-DIFF, eq. (8), about a centre `o`):  `p -> o + R(k(p) theta, w) (p - o)`

with `k(p) = exp(-rho^2 |p - c|^2)` (eq. (5)). The orientation map Psi is the composition of
steps `q -> v2^{k2(p_j)} (x) q` (eq. (5)), where `p_j` is the position entering step j.

The numpy code here is the reference implementation; `mapping._kernels` holds compiled
(numba) versions of the same loops, tested against it to 1e-12.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping import _kernels
from mapping.base import Map
from mapping.errors import MappingError

TRANSLATION = 0
ROTATION = 1


class Steps:
    """The parameters of J position steps and J2 orientation steps, as flat arrays."""

    def __init__(
        self,
        kind: np.ndarray,
        centre: np.ndarray,
        rho: np.ndarray,
        vec: np.ndarray,
        origin: np.ndarray,
        o_centre: np.ndarray,
        o_rho: np.ndarray,
        o_rotvec: np.ndarray,
    ) -> None:
        self.kind = np.ascontiguousarray(kind, dtype=np.int64).reshape(-1)
        self.centre = np.ascontiguousarray(centre, dtype=float).reshape(-1, 3)
        self.rho = np.ascontiguousarray(rho, dtype=float).reshape(-1)
        self.vec = np.ascontiguousarray(vec, dtype=float).reshape(-1, 3)
        self.origin = np.ascontiguousarray(origin, dtype=float).reshape(-1, 3)
        self.o_centre = np.ascontiguousarray(o_centre, dtype=float).reshape(-1, 3)
        self.o_rho = np.ascontiguousarray(o_rho, dtype=float).reshape(-1)
        self.o_rotvec = np.ascontiguousarray(o_rotvec, dtype=float).reshape(-1, 3)
        n = self.kind.shape[0]
        if not (self.centre.shape[0] == self.rho.shape[0] == self.vec.shape[0] == n) or (
            self.origin.shape[0] != n
        ):
            raise MappingError("params: position step arrays differ in length")
        m = self.o_centre.shape[0]
        if not (self.o_rho.shape[0] == self.o_rotvec.shape[0] == m):
            raise MappingError("params: orientation step arrays differ in length")
        for name in ("centre", "rho", "vec", "origin", "o_centre", "o_rho", "o_rotvec"):
            if not np.isfinite(getattr(self, name)).all():
                raise MappingError(f"params: non-finite values in {name}")
        if not np.isin(self.kind, (TRANSLATION, ROTATION)).all():
            raise MappingError("params: unknown step kind")
        # unit axes and angles of the rotation steps, precomputed
        ang = np.linalg.norm(self.vec, axis=1)
        self.angle = np.where(self.kind == ROTATION, ang, 0.0)
        safe = np.where(ang > 0, ang, 1.0)
        self.axis = np.where((self.kind == ROTATION)[:, None], self.vec / safe[:, None], 0.0)
        o_ang = np.linalg.norm(self.o_rotvec, axis=1)
        self.o_angle = o_ang
        o_safe = np.where(o_ang > 0, o_ang, 1.0)
        self.o_axis = self.o_rotvec / o_safe[:, None]

    @property
    def n_position(self) -> int:
        return int(self.kind.shape[0])

    @property
    def n_orientation(self) -> int:
        return int(self.o_rho.shape[0])

    @classmethod
    def empty(cls) -> Steps:
        z3 = np.zeros((0, 3))
        z = np.zeros(0)
        return cls(np.zeros(0, dtype=np.int64), z3, z, z3, z3, z3, z, z3)

    def to_params(self) -> dict[str, Any]:
        return {
            "kind": self.kind.tolist(),
            "centre": self.centre.tolist(),
            "rho": self.rho.tolist(),
            "vec": self.vec.tolist(),
            "origin": self.origin.tolist(),
            "o_centre": self.o_centre.tolist(),
            "o_rho": self.o_rho.tolist(),
            "o_rotvec": self.o_rotvec.tolist(),
        }

    @classmethod
    def from_params(cls, d: Mapping[str, Any]) -> Steps:
        try:
            return cls(
                np.asarray(d["kind"], dtype=np.int64),
                np.asarray(d["centre"], dtype=float),
                np.asarray(d["rho"], dtype=float),
                np.asarray(d["vec"], dtype=float),
                np.asarray(d["origin"], dtype=float),
                np.asarray(d["o_centre"], dtype=float),
                np.asarray(d["o_rho"], dtype=float),
                np.asarray(d["o_rotvec"], dtype=float),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"params: malformed steps ({exc})") from None


# -- numpy reference --------------------------------------------------------------------------


def apply_step(P: np.ndarray, s: Steps, j: int) -> np.ndarray:
    """Position step j applied to points P (N, 3)."""
    d = P - s.centre[j]
    k = np.exp(-(s.rho[j] ** 2) * np.einsum("ij,ij->i", d, d))
    if s.kind[j] == TRANSLATION:
        return P + k[:, None] * s.vec[j]
    return s.origin[j] + rotate(P - s.origin[j], s.axis[j], k * s.angle[j])


def rotate(u: np.ndarray, w: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Rotate vectors u (N, 3) about the unit axis w (3,) by angles a (N,) (Rodrigues)."""
    c = np.cos(a)[:, None]
    sn = np.sin(a)[:, None]
    wu = np.cross(w, u)
    return u * c + wu * sn + np.outer(u @ w, w) * (1.0 - c)


def step_jacobian(P: np.ndarray, s: Steps, j: int) -> np.ndarray:
    """Jacobian (N, 3, 3) of position step j at points P (N, 3)."""
    d = P - s.centre[j]
    k = np.exp(-(s.rho[j] ** 2) * np.einsum("ij,ij->i", d, d))
    gk = (-2.0 * s.rho[j] ** 2 * k)[:, None] * d  # grad k, (N, 3)
    if s.kind[j] == TRANSLATION:
        return np.eye(3) + s.vec[j][None, :, None] * gk[:, None, :]
    w = s.axis[j]
    a = k * s.angle[j]
    c = np.cos(a)[:, None, None]
    sn = np.sin(a)[:, None, None]
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    R = c * np.eye(3) + sn * W + (1.0 - c) * np.outer(w, w)
    Ru = np.einsum("nij,nj->ni", R, P - s.origin[j])
    dRu = np.cross(w, Ru) * s.angle[j]  # d(R u)/d(angle) * theta
    return R + dRu[:, :, None] * gk[:, None, :]


def orientation_step(P: np.ndarray, Q: np.ndarray, s: Steps, j: int) -> np.ndarray:
    """Orientation step j: `v2^{k2(P)} (x) Q`."""
    d = P - s.o_centre[j]
    k = np.exp(-(s.o_rho[j] ** 2) * np.einsum("ij,ij->i", d, d))
    half = 0.5 * k * s.o_angle[j]
    aw = np.cos(half)
    axyz = np.sin(half)[:, None] * s.o_axis[j]
    bw, bx, by, bz = Q.T
    ax, ay, az = axyz.T
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def position_numpy(P: np.ndarray, s: Steps) -> np.ndarray:
    for j in range(s.n_position):
        P = apply_step(P, s, j)
    return P


def jacobian_numpy(P: np.ndarray, s: Steps) -> np.ndarray:
    J = np.broadcast_to(np.eye(3), (P.shape[0], 3, 3)).copy()
    for j in range(s.n_position):
        J = step_jacobian(P, s, j) @ J
        P = apply_step(P, s, j)
    return J


def orientation_numpy(P: np.ndarray, Q: np.ndarray, s: Steps) -> np.ndarray:
    for j in range(s.n_orientation):
        Q = orientation_step(P, Q, s, j)
        if j < s.n_position:
            P = apply_step(P, s, j)
    return Q


# -- the map ----------------------------------------------------------------------------------


class StepMap(Map):
    """`Phi_J o ... o Phi_1 o prefix` with orientation steps (DIFF, R-DIFF, TA-DIFF)."""

    kind = "steps"

    def __init__(
        self,
        *,
        method: str,
        src: np.ndarray,
        dst: np.ndarray,
        report: Any,
        steps: Steps,
        prefix: Any = None,
        has_orientation: bool = False,
    ) -> None:
        super().__init__(method=method, src=src, dst=dst, report=report)
        self.steps = steps
        self.prefix = prefix
        self.has_orientation = bool(has_orientation)
        self._packed = None

    @property
    def maps_orientation(self) -> bool:
        return self.has_orientation

    # numpy reference paths (also used when numba is disabled)
    def _position_numpy(self, P: np.ndarray) -> np.ndarray:
        if self.prefix is not None:
            P = self.prefix.position(P)
        return position_numpy(P, self.steps)

    def _jacobian_numpy(self, P: np.ndarray) -> np.ndarray:
        if self.prefix is not None:
            J0 = self.prefix.jacobian(P)
            P = self.prefix.position(P)
            return jacobian_numpy(P, self.steps) @ J0
        return jacobian_numpy(P, self.steps)

    def _orientation_numpy(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        if self.prefix is not None:
            Q = self.prefix.orientation(P, Q)
            P = self.prefix.position(P)
        return orientation_numpy(P, Q, self.steps)

    def _pack(self) -> tuple:
        if self._packed is None:
            s = self.steps
            pre = self.prefix.packed() if self.prefix is not None else _kernels.NO_PREFIX
            self._packed = (
                s.kind,
                s.centre,
                s.rho,
                s.vec,
                s.origin,
                s.axis,
                s.angle,
                s.o_centre,
                s.o_rho,
                s.o_axis,
                s.o_angle,
                pre,
            )
        return self._packed

    def _position(self, P: np.ndarray) -> np.ndarray:
        if _kernels.enabled():
            return _kernels.steps().position_batch(np.ascontiguousarray(P), *self._pack())
        return self._position_numpy(P)

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        if _kernels.enabled():
            return _kernels.steps().jacobian_batch(np.ascontiguousarray(P), *self._pack())
        return self._jacobian_numpy(P)

    def _orientation(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        if not self.has_orientation and self.prefix is None:
            return Q
        if _kernels.enabled():
            return _kernels.steps().orientation_batch(
                np.ascontiguousarray(P), np.ascontiguousarray(Q), *self._pack()
            )
        return self._orientation_numpy(P, Q)

    def _position1(self, p: np.ndarray) -> np.ndarray:
        if _kernels.enabled():
            return _kernels.steps().position_one(p, *self._pack())
        return self._position_numpy(p[None, :])[0]

    def _pose1(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if _kernels.enabled():
            return _kernels.steps().pose_one(p, q, *self._pack())
        P = p[None, :]
        return self._position_numpy(P)[0], self._orientation_numpy(P, q[None, :])[0]

    def _params(self) -> dict[str, Any]:
        return {
            "steps": self.steps.to_params(),
            "prefix": None if self.prefix is None else self.prefix.to_params(),
            "has_orientation": self.has_orientation,
        }

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> StepMap:
        try:
            steps = Steps.from_params(params["steps"])
            prefix = None
            if params.get("prefix") is not None:
                from mapping.twisted_affine import TwistedAffine

                prefix = TwistedAffine.from_params(params["prefix"])
            has_o = bool(params.get("has_orientation", False))
        except (KeyError, TypeError) as exc:
            raise MappingError(f"params: malformed step map ({exc})") from None
        return cls(steps=steps, prefix=prefix, has_orientation=has_o, **envelope)
