"""Baselines a practitioner would reach for: rigid (Kabsch), least-squares affine, and scipy's
thin-plate spline (`RBFInterpolator`). They are fitted and reported honestly: an affine map of
coplanar keypoints is rank-deficient (det 0, `quality` reports the fold), a thin-plate spline of
coplanar keypoints is singular (`MappingError`), and a mirror-image layout makes the exact affine
map orientation-reversing.

Orientations: `kabsch` rotates them by its rotation R; `affine` by the rotation factor of the
polar decomposition of its matrix (the nearest rotation; unchanged when the matrix is singular or
reflecting); `tps` leaves them unchanged.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping import quat
from mapping._report import measured_report
from mapping.base import FitReport, Map
from mapping.errors import MappingError

MIN_KEYPOINTS = 3


class _LinearMap(Map):
    """`p -> A p + t` with orientations rotated by `R_q` (None: unchanged)."""

    def __init__(self, *, A: np.ndarray, t: np.ndarray, Rq: np.ndarray | None, **envelope: Any):
        super().__init__(**envelope)
        self.A = np.asarray(A, dtype=float).reshape(3, 3)
        self.t = np.asarray(t, dtype=float).reshape(3)
        self.Rq = None if Rq is None else np.asarray(Rq, dtype=float).reshape(3, 3)
        self._q = None if self.Rq is None else quat.from_matrix(self.Rq)

    @property
    def maps_orientation(self) -> bool:
        return self.Rq is not None

    def _position(self, P: np.ndarray) -> np.ndarray:
        return P @ self.A.T + self.t

    def _position1(self, p: np.ndarray) -> np.ndarray:
        return self.A @ p + self.t

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.A, (P.shape[0], 3, 3)).copy()

    def _orientation(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        if self._q is None:
            return Q
        return quat.mul(self._q[None, :], Q)

    def _initial_inverse_guess(self, Y: np.ndarray) -> np.ndarray:
        try:
            return np.linalg.solve(self.A, (Y - self.t).T).T
        except np.linalg.LinAlgError:
            return super()._initial_inverse_guess(Y)

    def _params(self) -> dict[str, Any]:
        return {
            "A": self.A.tolist(),
            "t": self.t.tolist(),
            "Rq": None if self.Rq is None else self.Rq.tolist(),
        }

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> Map:
        try:
            return cls(A=params["A"], t=params["t"], Rq=params.get("Rq"), **envelope)
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"params: malformed linear map ({exc})") from None


class RigidMap(_LinearMap):
    kind = "kabsch"


class AffineMap(_LinearMap):
    kind = "affine"


def _kabsch(P: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pc, gc = P.mean(axis=0), G.mean(axis=0)
    H = (P - pc).T @ (G - gc)
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, gc - R @ pc


def _closed_form_report(m, method, dst, src_wxyz, dst_wxyz, t0, details=None) -> FitReport:
    """Report of a one-shot fit: no iterations, "converged" means within the paper's 5 mm."""
    return measured_report(
        m,
        method,
        dst,
        src_wxyz,
        dst_wxyz,
        iterations=0,
        converged=None,
        tol_m=0.005,
        tol_rad=0.01,
        t0=t0,
        details=details,
    )


def fit_kabsch(src, dst, src_wxyz, dst_wxyz) -> RigidMap:
    """The best rigid motion (rotation + translation, least squares; no options)."""
    t0 = time.perf_counter()
    R, t = _kabsch(src, dst)
    m = RigidMap(A=R, t=t, Rq=R, method="kabsch", src=src, dst=dst, report=None)
    m.report = _closed_form_report(m, "kabsch", dst, src_wxyz, dst_wxyz, t0)
    return m


def fit_affine(src, dst, src_wxyz, dst_wxyz) -> AffineMap:
    """Least-squares affine map `A p + t` (no options). With coplanar keypoints the
    minimum-norm solution is rank-deficient (det A = 0): reported by `quality` as a fold."""
    t0 = time.perf_counter()
    X = np.hstack([src, np.ones((src.shape[0], 1))])
    sol, _, rank, _ = np.linalg.lstsq(X, dst, rcond=None)
    A = sol[:3].T
    t = sol[3]
    Rq = None
    U, S, Vt = np.linalg.svd(A)
    if S[-1] > 1e-12 * max(S[0], 1e-300) and np.linalg.det(A) > 0:
        Rq = U @ Vt
    m = AffineMap(A=A, t=t, Rq=Rq, method="affine", src=src, dst=dst, report=None)
    m.report = _closed_form_report(
        m,
        "affine",
        dst,
        src_wxyz,
        dst_wxyz,
        t0,
        details={"rank": int(rank), "det": float(np.linalg.det(A))},
    )
    return m


class ThinPlateMap(Map):
    """scipy `RBFInterpolator(kernel="thin_plate_spline", degree=1)`, with its Jacobian."""

    kind = "tps"

    def __init__(self, *, y, coeffs, shift, scale, powers, **envelope: Any) -> None:
        super().__init__(**envelope)
        self.y = np.asarray(y, dtype=float).reshape(-1, 3)
        self.coeffs = np.asarray(coeffs, dtype=float).reshape(-1, 3)
        self.shift = np.asarray(shift, dtype=float).reshape(3)
        self.scale = np.asarray(scale, dtype=float).reshape(3)
        self.powers = np.asarray(powers, dtype=np.int64).reshape(-1, 3)
        n = self.y.shape[0]
        if self.coeffs.shape[0] != n + self.powers.shape[0]:
            raise MappingError("params: thin-plate coefficients do not match the centres")
        if (self.powers.sum(axis=1) > 1).any():
            raise MappingError("params: only degree-1 thin-plate splines are supported")

    def _split(self):
        n = self.y.shape[0]
        return self.coeffs[:n], self.coeffs[n:]

    def _position(self, P: np.ndarray) -> np.ndarray:
        w, c = self._split()
        D = P[:, None, :] - self.y[None]
        r = np.sqrt(np.einsum("nkj,nkj->nk", D, D))
        with np.errstate(divide="ignore", invalid="ignore"):
            phi = np.where(r > 0, r * r * np.log(np.where(r > 0, r, 1.0)), 0.0)
        X = (P - self.shift) / self.scale
        mono = np.prod(X[:, None, :] ** self.powers[None], axis=2)
        return phi @ w + mono @ c

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        w, c = self._split()
        D = P[:, None, :] - self.y[None]
        r = np.sqrt(np.einsum("nkj,nkj->nk", D, D))
        # d/dx (r^2 log r) = (2 log r + 1) (x - y)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(r > 0, 2.0 * np.log(np.where(r > 0, r, 1.0)) + 1.0, 0.0)
        J = np.einsum("nk,nkj,ki->nij", f, D, w)
        # degree-1 monomials: the constant has no gradient, x_a / scale_a has 1 / scale_a
        for row, pw in enumerate(self.powers):
            if pw.sum() == 1:
                a = int(np.argmax(pw))
                J[:, :, a] += c[row][None, :] / self.scale[a]
        return J

    def _params(self) -> dict[str, Any]:
        return {
            "y": self.y.tolist(),
            "coeffs": self.coeffs.tolist(),
            "shift": self.shift.tolist(),
            "scale": self.scale.tolist(),
            "powers": self.powers.tolist(),
        }

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> Map:
        try:
            return cls(
                **{k: params[k] for k in ("y", "coeffs", "shift", "scale", "powers")}, **envelope
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"params: malformed thin-plate map ({exc})") from None


def fit_tps(src, dst, src_wxyz, dst_wxyz) -> ThinPlateMap:
    """scipy's thin-plate spline interpolant (no options; K >= 4 not all coplanar)."""
    from scipy.interpolate import RBFInterpolator

    t0 = time.perf_counter()
    try:
        rbf = RBFInterpolator(src, dst, kernel="thin_plate_spline", degree=1)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise MappingError(
            f"src: the thin-plate spline is singular for these keypoints ({exc}); "
            "it needs at least 4 keypoints that are not coplanar"
        ) from None
    m = ThinPlateMap(
        y=rbf.y,
        coeffs=rbf._coeffs,
        shift=rbf._shift,
        scale=rbf._scale,
        powers=rbf.powers,
        method="tps",
        src=src,
        dst=dst,
        report=None,
    )
    if not np.isfinite(m.coeffs).all():
        raise MappingError("src: the thin-plate spline produced NaN for these keypoints")
    m.report = _closed_form_report(m, "tps", dst, src_wxyz, dst_wxyz, t0)
    return m
