"""`Map` (the interface every method satisfies) and `FitReport`.

A method subclasses `Map` and implements the batch primitives `_position`, `_jacobian` (and
`_orientation` when it maps orientations), plus `_params` / `_from_params` for serialisation.
Everything else (shape handling, validation, velocity, inverse, `to_dict`) is generic here.
See `mapping/README.md`, "Adding a method".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mapping import validate
from mapping.errors import MappingError

FORMAT = "replica.map"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class FitReport:
    """What a fit achieved. Errors are measured on the fitted map itself at the keypoints.

    `error_mean_m` is the paper's eq. (F_position) at the end of the fit (mean distance
    between mapped source keypoints and their goals); `iterations` is the number of RBF
    compositions (position steps; TA-DIFF counts only the compositions after its twisted
    affine part, like the paper's tables). Orientation errors are rotation angles [rad]
    (`2 |log(q_goal (x) conj(Psi(q)))|`), None when no orientations were fitted.
    """

    method: str
    error_mean_m: float
    error_max_m: float
    errors_m: tuple[float, ...]
    iterations: int
    converged: bool
    fit_s: float
    orientation_error_mean_rad: float | None = None
    orientation_error_max_rad: float | None = None
    orientation_errors_rad: tuple[float, ...] | None = None
    orientation_iterations: int = 0
    certificate: Any = None
    message: str = ""
    details: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["errors_m"] = list(self.errors_m)
        if self.orientation_errors_rad is not None:
            d["orientation_errors_rad"] = list(self.orientation_errors_rad)
        cert = self.certificate
        if cert is not None and hasattr(cert, "to_dict"):
            cert = cert.to_dict()
        d["certificate"] = cert
        d["details"] = _json_value(dict(self.details))
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], certificate: Any = None) -> FitReport:
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["errors_m"] = tuple(float(x) for x in kw.get("errors_m", ()))
        if kw.get("orientation_errors_rad") is not None:
            kw["orientation_errors_rad"] = tuple(float(x) for x in kw["orientation_errors_rad"])
        kw["certificate"] = certificate if certificate is not None else kw.get("certificate")
        kw["details"] = dict(kw.get("details") or {})
        return cls(**kw)


def _json_value(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    return v


class Map:
    """A fitted map from the primary workspace to a follower workspace.

    Subclasses implement (batch, already validated arrays):
      - `_position(P (N, 3)) -> (N, 3)`
      - `_jacobian(P (N, 3)) -> (N, 3, 3)`, analytic
      - `_orientation(P (N, 3), Q (N, 4) unit) -> (N, 4)` (default: orientation unchanged)
      - `_params() -> dict` (JSON-safe) and `classmethod _from_params(params, **envelope)`
    and set the class attribute `kind` (the serialisation registry key).
    Optional fast paths: `_position1(p (3,)) -> (3,)` and `_pose1(p, q) -> ((3,), (4,))`.
    """

    kind: ClassVar[str] = ""
    #: damped Newton settings of inverse_position
    inverse_tol_m: ClassVar[float] = 1e-9

    def __init__(self, *, method: str, src: np.ndarray, dst: np.ndarray, report: FitReport) -> None:
        self.method = method
        self.src = np.array(src, dtype=float)
        self.dst = np.array(dst, dtype=float)
        self.src.setflags(write=False)
        self.dst.setflags(write=False)
        self.report = report

    # -- to implement ---------------------------------------------------------------------
    def _position(self, P: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _orientation(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return Q

    def _params(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> Map:
        raise NotImplementedError

    # -- optional fast paths --------------------------------------------------------------
    def _position1(self, p: np.ndarray) -> np.ndarray:
        return self._position(p[None, :])[0]

    def _pose1(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._position1(p), self._orientation(p[None, :], q[None, :])[0]

    # -- public, generic ------------------------------------------------------------------
    @property
    def maps_orientation(self) -> bool:
        """Whether an orientation map Psi was fitted (else `orientation` is the identity)."""
        return False

    def position(self, p: Any) -> np.ndarray:
        """Mapped position(s): `(3,)` -> `(3,)`, `(N, 3)` -> `(N, 3)` [m]."""
        p1 = _fast_vec(p, 3)
        if p1 is not None:
            return self._position1(p1)
        P, single = validate.as_points("p", p)
        if single:
            return self._position1(P[0])
        return self._position(P)

    def orientation(self, p: Any, wxyz: Any) -> np.ndarray:
        """Mapped orientation(s) (wxyz, w >= 0) of the pose(s) at position(s) `p`."""
        P, single_p = validate.as_points("p", p)
        Q, single_q = validate.as_quats("wxyz", wxyz)
        if single_p != single_q or P.shape[0] != Q.shape[0]:
            raise MappingError(
                f"wxyz: shape {np.shape(wxyz)} does not match p's {np.shape(p)} "
                "((3,) with (4,), or (N, 3) with (N, 4))"
            )
        out = self._orientation(P, Q)
        out = np.where(out[:, :1] < 0, -out, out)
        return out[0] if single_p else out

    def pose(self, p: Any, wxyz: Any) -> tuple[np.ndarray, np.ndarray]:
        """Mapped position and orientation together (one pass for a single pose)."""
        p1 = _fast_vec(p, 3)
        q1 = _fast_vec(wxyz, 4)
        if p1 is not None and q1 is not None:
            n = math.sqrt(q1[0] * q1[0] + q1[1] * q1[1] + q1[2] * q1[2] + q1[3] * q1[3])
            if n >= validate.ZERO_QUAT_TOL:
                pos, q = self._pose1(p1, q1 / n)
                return pos, (-q if q[0] < 0 else q)
        P, single_p = validate.as_points("p", p)
        Q, single_q = validate.as_quats("wxyz", wxyz)
        if single_p != single_q or P.shape[0] != Q.shape[0]:
            raise MappingError(
                f"wxyz: shape {np.shape(wxyz)} does not match p's {np.shape(p)} "
                "((3,) with (4,), or (N, 3) with (N, 4))"
            )
        if single_p:
            pos, q = self._pose1(P[0], Q[0])
            return pos, (-q if q[0] < 0 else q)
        out = self._orientation(P, Q)
        return self._position(P), np.where(out[:, :1] < 0, -out, out)

    def jacobian(self, p: Any) -> np.ndarray:
        """Analytic Jacobian d position / d p: `(3, 3)` or `(N, 3, 3)`."""
        P, single = validate.as_points("p", p)
        J = self._jacobian(P)
        return J[0] if single else J

    def velocity(self, p: Any, v: Any) -> np.ndarray:
        """Follower linear velocity `J(p) v` for a primary velocity `v` at `p` [m/s]."""
        P, single = validate.as_points("p", p)
        V, single_v = validate.as_points("v", v)
        if single != single_v or P.shape[0] != V.shape[0]:
            raise MappingError(f"v: shape {np.shape(v)} does not match p's {np.shape(p)}")
        out = np.einsum("nij,nj->ni", self._jacobian(P), V)
        return out[0] if single else out

    def inverse_position(
        self, p_hat: Any, *, p0: Any = None, max_iterations: int = 100
    ) -> np.ndarray:
        """The primary position(s) mapped to `p_hat` (damped Newton on the analytic Jacobian).

        Converges to `inverse_tol_m` (1e-9 m) in the follower space; raises `MappingError`
        if a point does not converge (e.g. the map folds, or `p_hat` is outside its image).
        """
        Y, single = validate.as_points("p_hat", p_hat)
        if p0 is None:
            X = self._initial_inverse_guess(Y)
        else:
            X, _ = validate.as_points("p0", p0)
            if X.shape != Y.shape:
                raise MappingError(f"p0: shape {np.shape(p0)} does not match p_hat's")
            X = X.copy()
        X = _newton_inverse(self, Y, X, self.inverse_tol_m, max_iterations)
        return X[0] if single else X

    def _initial_inverse_guess(self, Y: np.ndarray) -> np.ndarray:
        """Start of the Newton iteration: the nearest keypoint's source, offset by the
        keypoint displacement (a translation guess), which is inside the basin in practice."""
        d = np.linalg.norm(Y[:, None, :] - self.dst[None, :, :], axis=-1)
        k = np.argmin(d, axis=1)
        return Y - self.dst[k] + self.src[k]

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe, versioned description; `mapping.from_dict` restores an equal map."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "kind": self.kind,
            "method": self.method,
            "src": self.src.tolist(),
            "dst": self.dst.tolist(),
            "report": self.report.to_dict(),
            "params": _json_value(self._params()),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Map:
        """Restore a map of this class from `to_dict()` output (envelope already checked)."""
        try:
            src = np.asarray(d["src"], dtype=float).reshape(-1, 3)
            dst = np.asarray(d["dst"], dtype=float).reshape(-1, 3)
            report = FitReport.from_dict(d["report"])
            params = d["params"]
            method = str(d["method"])
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"d: malformed map description ({exc})") from None
        return cls._from_params(params, method=method, src=src, dst=dst, report=report)

    def __repr__(self) -> str:
        r = self.report
        return (
            f"<{type(self).__name__} method={self.method!r} K={self.src.shape[0]} "
            f"iterations={r.iterations} error_max={r.error_max_m * 1e3:.3g} mm>"
        )


def _fast_vec(v: Any, n: int) -> np.ndarray | None:
    """`v` itself if it is a finite float64 ndarray of shape (n,) (the control loop's hot
    path skips the general validation), else None."""
    ok = type(v) is np.ndarray and v.shape == (n,) and v.dtype == np.float64
    return v if ok and math.isfinite(float(v.sum())) else None


def _newton_inverse(
    m: Map, Y: np.ndarray, X: np.ndarray, tol: float, max_iterations: int
) -> np.ndarray:
    X = X.copy()
    active = np.arange(Y.shape[0])
    for _ in range(max_iterations):
        F = m._position(X[active]) - Y[active]
        err = np.linalg.norm(F, axis=1)
        done = err <= tol
        active_next = active[~done]
        if active_next.size == 0:
            return X
        Xa = X[active_next]
        Fa = F[~done]
        ea = err[~done]
        J = m._jacobian(Xa)
        try:
            step = np.linalg.solve(J, -Fa[..., None])[..., 0]
        except np.linalg.LinAlgError:
            # a singular Jacobian: fall back to a damped least-squares step
            JT = np.swapaxes(J, 1, 2)
            A = JT @ J + 1e-9 * np.eye(3)
            step = np.linalg.solve(A, -(JT @ Fa[..., None]))[..., 0]
        # damping: halve the step until the residual decreases (at most 30 halvings)
        t = np.ones(len(active_next))
        newX = Xa + step
        newE = np.linalg.norm(m._position(newX) - Y[active_next], axis=1)
        for _ in range(30):
            worse = ~(newE < ea) & ~(newE <= tol)
            if not worse.any():
                break
            t[worse] *= 0.5
            newX[worse] = Xa[worse] + t[worse, None] * step[worse]
            newE[worse] = np.linalg.norm(m._position(newX[worse]) - Y[active_next][worse], axis=1)
        X[active_next] = newX
        active = active_next
    F = m._position(X[active]) - Y[active]
    err = np.linalg.norm(F, axis=1)
    if (err > tol).any():
        i = int(active[np.argmax(err)])
        raise MappingError(
            f"p_hat: the inverse did not converge at row {i} (residual {err.max():.3g} m after "
            f"{max_iterations} Newton steps); the point may lie outside the map's image"
        )
    return X
