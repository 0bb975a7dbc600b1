"""The twisted affine transformation of TA-DIFF (eqs. (9)-(12), the appendix).

    Phi_TA(p) = M Tw(p - p_bar) + g_bar,   M = R_scaling R_shear R_rotation R_reflection

with `p_bar`, `g_bar` the centroids of the source and goal keypoints (Algorithm 2's `T` is the
centroid difference; the coordinates are centred on the source keypoints so the twist's
sigmoids act around them). Twist angles `phi_t(x) = phi_t0 sigma(rho_sig x)`,
`theta_t(.) = theta_t0 sigma(rho_sig .)` (eq. (10)) on centred coordinates.

Twists:
- `"true"` (default): rotate about x by `phi_t(x)`, then about y by `theta_t(y')` of the
  rotated point. Each factor is a rotation whose angle depends only on the coordinate along its
  own axis, so `det = 1` everywhere: a diffeomorphism for any `rho_sig`.
- `"paper"`: the appendix's `P R_pitch(theta_t(y)) P R_roll(phi_t(x)) + (I - P)`,
  `P = diag(1, 1, 0)`, which expands to `[[cos theta_t, 0, 0], [0, cos phi_t, -sin phi_t],
  [0, 0, 1]]` applied to `p`: a projection, not a rotation. Its Jacobian determinant vanishes
  where `phi_t = pi/2` and is negative beyond, so the map folds. Kept for reproduction only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping.errors import MappingError

TWISTS = ("true", "paper")
_MODE = {"none": 0, "true": 1, "paper": 2}


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def shear(sxy: float, sxz: float, syz: float) -> np.ndarray:
    return np.array([[1.0, sxy, sxz], [0.0, 1.0, syz], [0.0, 0.0, 1.0]])


def twist(X: np.ndarray, mode: str, phi0: float, theta0: float, rho: float) -> np.ndarray:
    """Twist of centred points X (N, 3)."""
    if mode == "none" or (phi0 == 0.0 and theta0 == 0.0):
        return X.copy()
    x, y, z = X.T
    phi = phi0 * sigmoid(rho * x)
    cp, sp = np.cos(phi), np.sin(phi)
    if mode == "paper":
        th = theta0 * sigmoid(rho * y)
        return np.stack([np.cos(th) * x, cp * y - sp * z, z], axis=1)
    y1 = cp * y - sp * z
    z1 = sp * y + cp * z
    th = theta0 * sigmoid(rho * y1)
    ct, st = np.cos(th), np.sin(th)
    return np.stack([ct * x + st * z1, y1, -st * x + ct * z1], axis=1)


def twist_jacobian(X: np.ndarray, mode: str, phi0: float, theta0: float, rho: float) -> np.ndarray:
    """Jacobian (N, 3, 3) of the twist at centred points X."""
    n = X.shape[0]
    J = np.zeros((n, 3, 3))
    if mode == "none" or (phi0 == 0.0 and theta0 == 0.0):
        J[:] = np.eye(3)
        return J
    x, y, z = X.T
    sx = sigmoid(rho * x)
    phi = phi0 * sx
    dphi = phi0 * rho * sx * (1.0 - sx)
    cp, sp = np.cos(phi), np.sin(phi)
    if mode == "paper":
        sy = sigmoid(rho * y)
        th = theta0 * sy
        dth = theta0 * rho * sy * (1.0 - sy)
        J[:, 0, 0] = np.cos(th)
        J[:, 0, 1] = -x * np.sin(th) * dth
        J[:, 1, 0] = dphi * (-sp * y - cp * z)
        J[:, 1, 1] = cp
        J[:, 1, 2] = -sp
        J[:, 2, 2] = 1.0
        return J
    y1 = cp * y - sp * z
    z1 = sp * y + cp * z
    J1 = np.zeros((n, 3, 3))
    J1[:, 0, 0] = 1.0
    J1[:, 1, 0] = -z1 * dphi
    J1[:, 1, 1] = cp
    J1[:, 1, 2] = -sp
    J1[:, 2, 0] = y1 * dphi
    J1[:, 2, 1] = sp
    J1[:, 2, 2] = cp
    sy = sigmoid(rho * y1)
    th = theta0 * sy
    dth = theta0 * rho * sy * (1.0 - sy)
    ct, st = np.cos(th), np.sin(th)
    x2 = ct * x + st * z1
    z2 = -st * x + ct * z1
    J2 = np.zeros((n, 3, 3))
    J2[:, 0, 0] = ct
    J2[:, 0, 1] = dth * z2
    J2[:, 0, 2] = st
    J2[:, 1, 1] = 1.0
    J2[:, 2, 0] = -st
    J2[:, 2, 1] = -dth * x2
    J2[:, 2, 2] = ct
    return J2 @ J1


class TwistedAffine:
    """`p -> M Tw(p - p_bar) + g_bar` (the prefix of a TA-DIFF `StepMap`)."""

    def __init__(
        self,
        M: np.ndarray,
        p_bar: np.ndarray,
        g_bar: np.ndarray,
        mode: str,
        phi0: float,
        theta0: float,
        rho_sig: float,
        params: Mapping[str, Any] | None = None,
    ) -> None:
        self.M = np.asarray(M, dtype=float).reshape(3, 3)
        self.p_bar = np.asarray(p_bar, dtype=float).reshape(3)
        self.g_bar = np.asarray(g_bar, dtype=float).reshape(3)
        if mode not in _MODE:
            raise MappingError(f"params: unknown twist mode {mode!r}")
        self.mode = mode
        self.phi0 = float(phi0)
        self.theta0 = float(theta0)
        self.rho_sig = float(rho_sig)
        self.params = dict(params or {})
        vals = np.concatenate(
            [self.M.ravel(), self.p_bar, self.g_bar, [self.phi0, self.theta0, self.rho_sig]]
        )
        if not np.isfinite(vals).all():
            raise MappingError("params: non-finite twisted affine parameters")

    def position(self, P: np.ndarray) -> np.ndarray:
        W = twist(P - self.p_bar, self.mode, self.phi0, self.theta0, self.rho_sig)
        return W @ self.M.T + self.g_bar

    def jacobian(self, P: np.ndarray) -> np.ndarray:
        Jt = twist_jacobian(P - self.p_bar, self.mode, self.phi0, self.theta0, self.rho_sig)
        return self.M[None] @ Jt

    def orientation(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """Orientations pass the prefix unchanged (Psi's RBF steps fit them)."""
        return Q

    def packed(self) -> np.ndarray:
        """Flat parameters for the compiled kernels: mode, p_bar, g_bar, M, phi0, theta0, rho."""
        return np.concatenate(
            [
                [float(_MODE[self.mode])],
                self.p_bar,
                self.g_bar,
                self.M.ravel(),
                [self.phi0, self.theta0, self.rho_sig],
            ]
        )

    def to_params(self) -> dict[str, Any]:
        return {
            "M": self.M.tolist(),
            "p_bar": self.p_bar.tolist(),
            "g_bar": self.g_bar.tolist(),
            "twist": self.mode,
            "phi_t0": self.phi0,
            "theta_t0": self.theta0,
            "rho_sig": self.rho_sig,
            "table1": self.params,
        }

    @classmethod
    def from_params(cls, d: Mapping[str, Any]) -> TwistedAffine:
        try:
            return cls(
                d["M"],
                d["p_bar"],
                d["g_bar"],
                d["twist"],
                d["phi_t0"],
                d["theta_t0"],
                d["rho_sig"],
                d.get("table1"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"params: malformed twisted affine prefix ({exc})") from None
