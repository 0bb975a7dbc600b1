"""The certified map "cdiff": exact at the keypoints, a proven orientation-preserving
diffeomorphism of all of R^3, with a low gradient. See `mapping/README.md`, "cdiff".

    Phi = S_n o ... o S_1 o T_m o ... o T_1 o A,   A p = M p + b (det M > 0)
    T_k(y) = o + R(theta_k(y), w) (y - o)   (a swirl, theta_k a function of rho and z only)
    S_j(y) = y + d_j(y),   d_j(y) = sum_i W_ji exp(-|y - C_ji|^2 / (2 sigma_j^2))

A swirl turns every circle about its axis w rigidly by an angle that depends only on the
circle (rho from the axis, z along it): det DT = 1, the inverse is the opposite swirl, and
||DT|| <= its closed-form `swirl_gradient_bound`. The swirls undo swapped or crossing keypoint
pairs before the steps (`_uncrossing_swirls`).

Each `d_j` interpolates (a fraction t_j of) the residuals of the keypoints where they stand
after the previous steps, and its Lipschitz constant over all of R^3 is bounded from above by
a branch and bound (`mapping._kernels_cdiff.lipschitz_bound`) to L_j < 1. Then S_j is a
diffeomorphism (injective since |d(x) - d(y)| <= L_j |x - y| < |x - y|, onto by Banach's
fixed point theorem, det(I + Dd) >= (1 - L_j)^3 > 0), and so is Phi, with

    ||DPhi|| <= ||M|| prod ||DT_k|| prod(1 + L_j),   det DPhi >= det M prod (1 - L_j)^3 > 0.

The keypoints move along straight lines to their goals (the residual of every keypoint shrinks
by the same factor 1 - t_j per step), so the fit ends with an exact step (t = 1) in a few steps.

Orientations (when given): `Psi(p, q) = exp(omega(p)) (x) q0 (x) q`, where q0 is the mean of
the keypoint rotations `dst_q (x) conj(src_q)` and `omega` is a Gaussian RBF interpolant of the
rotation vectors that remain, so Psi is exact at the keypoints and smooth in p.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import time
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mapping import _kernels, quat, validate
from mapping._report import measured_report
from mapping.base import FitReport, Map
from mapping.errors import MappingError
from mapping.quality import lipschitz_lower_bound

MIN_KEYPOINTS = 1

#: branch-and-bound effort per step (boxes) before it settles for a looser, still valid bound
_MAX_BOXES = 30_000
#: grid per axis of the fit-time gradient estimate over the keypoints' padded bounding box
_ESTIMATE_GRID = 6
#: a step scaled below this share of the residual counts as a stall (candidate abandoned)
_MIN_STEP = 0.02
#: a certified bound this many times the largest value seen also abandons the candidate
_MAX_LOOSENESS = 3.0
#: most candidates fitted certified (in the order of their sampled ranking) before giving up
_MAX_CERTIFIED_TRIES = 3
#: two keypoints whose straight paths come closer than this share of their distance "cross"
_CROSSING = 0.3
#: swirl widths tried, in units of the swirl's radius
_SWIRL_WIDTHS = (0.75, 1.0, 1.5, 2.5)
#: c_z / c_rho tried: 1 is a ball; larger values confine the swirl to a slab about the plane
#: of the pair (fewer other keypoints carried along)
_SWIRL_SLABS = (1.0, 4.0, 16.0)
_AFFINES = ("similarity", "rigid", "affine", "auto")


@dataclasses.dataclass(frozen=True)
class Certificate:
    """Why a `CertifiedMap` is an orientation-preserving diffeomorphism of R^3.

    `step_lipschitz[j]` is a proven upper bound of the Lipschitz constant of step j's
    displacement over all of R^3 (each < 1); `step_lipschitz_seen[j]` the largest value the
    bound search met (so the bound is tight to `step_lipschitz[j] / step_lipschitz_seen[j]`).
    `affine_det` > 0 and `affine_singular_values` describe the affine part;
    `swirl_gradient_bounds[j]` >= sup ||J|| of swirl j (det J = 1 exactly; its inverse is the
    swirl with the opposite angle, with the same bound). The global bounds
    follow: `gradient_bound` >= sup ||J||, `det_lower_bound` <= inf det J (> 0), and
    `inverse_gradient_bound` >= sup ||J^-1||.
    """

    affine_det: float
    affine_singular_values: tuple[float, float, float]
    step_lipschitz: tuple[float, ...]
    step_lipschitz_seen: tuple[float, ...]
    gradient_bound: float
    det_lower_bound: float
    inverse_gradient_bound: float
    lipschitz_rel_tol: float
    orientation_preserving: bool = True
    swirl_gradient_bounds: tuple[float, ...] = ()

    @property
    def valid(self) -> bool:
        """The conditions of the proof hold (det > 0, every step's bound < 1)."""
        return (
            self.affine_det > 0
            and all(0 <= L < 1 for L in self.step_lipschitz)
            and all(math.isfinite(g) and g >= 1 for g in self.swirl_gradient_bounds)
            and self.det_lower_bound > 0
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["affine_singular_values"] = list(self.affine_singular_values)
        d["step_lipschitz"] = list(self.step_lipschitz)
        d["step_lipschitz_seen"] = list(self.step_lipschitz_seen)
        d["swirl_gradient_bounds"] = list(self.swirl_gradient_bounds)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Certificate:
        try:
            return cls(
                affine_det=float(d["affine_det"]),
                affine_singular_values=tuple(float(x) for x in d["affine_singular_values"]),  # type: ignore[arg-type]
                step_lipschitz=tuple(float(x) for x in d["step_lipschitz"]),
                step_lipschitz_seen=tuple(float(x) for x in d["step_lipschitz_seen"]),
                gradient_bound=float(d["gradient_bound"]),
                det_lower_bound=float(d["det_lower_bound"]),
                inverse_gradient_bound=float(d["inverse_gradient_bound"]),
                lipschitz_rel_tol=float(d["lipschitz_rel_tol"]),
                orientation_preserving=bool(d.get("orientation_preserving", True)),
                swirl_gradient_bounds=tuple(float(x) for x in d.get("swirl_gradient_bounds", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"d: malformed cdiff certificate ({exc})") from None


#: columns of a swirl: o (3), w (3, unit), theta0, c_rho, r0^2, c_z, c_q, delta0, delta1, edge
#: (the last three are the hyperbolic profile's, used when delta1 > 0; see `swirl_numpy`)
SWIRL_COLUMNS = 14


def as_swirls(a: Any) -> np.ndarray:
    """Swirl parameters as a contiguous (n, 14) array. Rows of 10 or 11 (maps saved before
    the c_q or the hyperbolic columns existed) get zeros there: the profile they were built
    with."""
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return np.zeros((0, SWIRL_COLUMNS))
    a = a.reshape(1, -1) if a.ndim == 1 else a.reshape(a.shape[0], -1)
    if a.shape[1] in (10, 11):
        a = np.concatenate([a, np.zeros((a.shape[0], SWIRL_COLUMNS - a.shape[1]))], axis=1)
    if a.shape[1] != SWIRL_COLUMNS:
        raise ValueError(f"swirls need {SWIRL_COLUMNS} columns, got {a.shape[1]}")
    hyp = a[:, 12] > 0
    if hyp.any():
        h = a[hyp]
        if not (
            (h[:, 8] > 0).all()
            and (h[:, 11] >= 0).all()
            and (h[:, 12] > h[:, 11]).all()
            and ((h[:, 13] > 0) & (h[:, 13] <= 0.5)).all()
        ):
            raise ValueError(
                "hyperbolic swirls need r0^2 > 0, 0 <= delta0 < delta1 and 0 < edge <= 0.5"
            )
    return np.ascontiguousarray(a)


def hyperbolic_shear(sw: np.ndarray) -> float:
    """sup rho |grad theta| of a hyperbolic swirl: theta0 / ((1 - edge) (delta1 - delta0))
    (rho |grad delta| = 1: delta is a distance in the metric |dx| / rho)."""
    return float(_ramp_shear(sw[6], sw[11], sw[12], sw[13]))


def _ramp_shear(th0: Any, d0: Any, d1: Any, edge: float) -> Any:
    """`hyperbolic_shear` of scalars or arrays of parameters."""
    return np.abs(th0) / ((1.0 - edge) * (d1 - d0))


def shear_norm(sh: Any) -> Any:
    """||R (I + s a b^T)|| for orthonormal a, b (a swirl's Jacobian with shear s, scalar or
    array): s / 2 + sqrt(1 + s^2 / 4)."""
    return 0.5 * sh + np.sqrt(1.0 + 0.25 * sh * sh)


def swirl_gradient_bound(sw: np.ndarray) -> float:
    """sup ||J|| of a swirl: ||J|| <= 1 + rho |grad theta| (J = R + (w x R e) (x) grad theta,
    |w x R e| = rho), with theta = theta0 exp(-c_rho D - c_q D^2 - c_z z^2), D = rho^2 - r0^2
    >= -r0^2, and rho |grad theta| <= 2 theta (|c_rho + 2 c_q D| rho^2 + c_z |z| rho).

    c_q = 0 (the Gaussian about the axis): with max x e^-x = 1/e and max x e^(-x^2) =
    1 / sqrt(2 e), 1 + 2 theta0 exp(c_rho r0^2) (1/e + sqrt(c_z / c_rho) / (2 e)).
    c_q > 0 (a ring): write -c_rho D - c_q D^2 = h - c_q X^2 with X = D + c_rho / (2 c_q),
    h = c_rho^2 / (4 c_q), k = r0^2 - c_rho / (2 c_q), so rho^2 = X + k >= 0 and
    |c_rho + 2 c_q D| = 2 c_q |X|; then |X| (X + k) e^(-c_q X^2) <= 1 / (c_q e) + |k| /
    sqrt(2 c_q e), rho e^(-c_q X^2) <= sqrt(max(k, 0)) + (4 c_q e)^(-1/4) and |z| e^(-c_z
    z^2) <= 1 / sqrt(2 c_z e).

    Hyperbolic swirls (delta1 > 0): exact, from `hyperbolic_shear`.
    """
    if len(sw) > 12 and sw[12] > 0:
        return float(shear_norm(hyperbolic_shear(sw)) * (1.0 + 1e-12))
    th0, c_rho, r02, c_z = abs(sw[6]), sw[7], sw[8], sw[9]
    c_q = sw[10] if len(sw) > 10 else 0.0
    if c_q <= 0:
        return float(
            1.0
            + 2.0
            * th0
            * math.exp(c_rho * r02)
            * (1.0 / math.e + math.sqrt(c_z / c_rho) / (2 * math.e))
        )
    h = c_rho * c_rho / (4.0 * c_q)
    k = r02 - c_rho / (2.0 * c_q)
    radial = 2.0 * c_q * (1.0 / (c_q * math.e) + abs(k) / math.sqrt(2.0 * c_q * math.e))
    rho_max = math.sqrt(max(k, 0.0)) + (4.0 * c_q * math.e) ** -0.25
    axial = (c_z / math.sqrt(2.0 * c_z * math.e) if c_z > 0 else 0.0) * rho_max
    return float((1.0 + 2.0 * th0 * math.exp(h) * (radial + axial)) * (1.0 + 1e-12))


def make_certificate(
    M: np.ndarray, Sw: np.ndarray, L: np.ndarray, seen: np.ndarray, rel_tol: float
) -> Certificate:
    """The certificate of `y -> M y + b`, swirls Sw (n, 14), then steps with Lipschitz bounds
    L (S,)."""
    sv = np.linalg.svd(M, compute_uv=False)
    det = float(np.linalg.det(M))
    L = np.asarray(L, dtype=float)
    sb = [swirl_gradient_bound(sw) for sw in as_swirls(Sw)]
    gsw = float(np.prod(sb)) if sb else 1.0
    return Certificate(
        affine_det=det,
        affine_singular_values=(float(sv[0]), float(sv[1]), float(sv[2])),
        step_lipschitz=tuple(float(x) for x in L),
        step_lipschitz_seen=tuple(float(x) for x in seen),
        gradient_bound=float(sv[0] * gsw * np.prod(1.0 + L)),
        det_lower_bound=float(det * np.prod((1.0 - L) ** 3)),
        inverse_gradient_bound=(float(gsw / (sv[2] * np.prod(1.0 - L))) if sv[2] > 0 else math.inf),
        lipschitz_rel_tol=float(rel_tol),
        swirl_gradient_bounds=tuple(sb),
    )


# -- numpy reference evaluation ---------------------------------------------------------------
def swirl_numpy(
    Y: np.ndarray, J: np.ndarray | None, sw: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None]:
    """A swirl y -> o + R(theta, w) (y - o) of Y (N, 3) (and J (N, 3, 3) <- DS J), theta =
    theta0 exp(-c_rho D - c_q D^2 - c_z z^2), D = rho^2 - r0^2 (z along w, rho from the
    axis)."""
    o, w, th0, c2s, r02, cz = sw[:3], sw[3:6], sw[6], sw[7], sw[8], sw[9]
    cq = sw[10] if len(sw) > 10 else 0.0
    E = Y - o
    z = E @ w
    rho2 = np.einsum("nj,nj->n", E, E) - z * z
    if len(sw) > 12 and sw[12] > 0:
        th, grad = _hyperbolic_angle(E, z, rho2, sw, J is not None)
    else:
        dl = rho2 - r02
        th = th0 * np.exp(-c2s * dl - cq * dl * dl - cz * z * z)
        if J is not None:
            ar = (c2s + 2.0 * cq * dl)[:, None]
            grad = -2.0 * th[:, None] * (ar * E + (cz - ar) * z[:, None] * w)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    RE = c * E + s * _cross(w, E) + (1 - c) * (E @ w)[:, None] * w
    if J is not None:
        R = (
            c[..., None] * np.eye(3)
            + s[..., None] * quat.skew(w)
            + (1 - c)[..., None] * np.outer(w, w)
        )
        U = _cross(w, RE)
        D = R + U[:, :, None] * grad[:, None, :]
        J = D @ J
    return o + RE, J


def ramp_numpy(t: np.ndarray, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """The hyperbolic profile h(t) and h'(t) (reference of `_kernels_cdiff._ramp`): 1 for
    t <= 0, 0 for t >= 1, slope -1 / (1 - edge) between, with quadratic ends of width edge."""
    s = 1.0 / (1.0 - edge)
    u = 1.0 - t
    h = np.select(
        [t <= 0, t < edge, t <= 1 - edge, t < 1],
        [1.0, 1.0 - 0.5 * s * t * t / edge, 1.0 - s * (t - 0.5 * edge), 0.5 * s * u * u / edge],
        0.0,
    )
    dh = np.select(
        [t <= 0, t < edge, t <= 1 - edge, t < 1], [0.0, -s * t / edge, -s, -s * u / edge], 0.0
    )
    return h, dh


def _hyperbolic_angle(
    E: np.ndarray, z: np.ndarray, rho2: np.ndarray, sw: np.ndarray, want_grad: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """theta (N,) and grad theta (N, 3) of a hyperbolic swirl at E = y - o (N, 3):
    theta = theta0 h((delta - delta0) / (delta1 - delta0)), delta the distance of (rho, z)
    from (r_c, 0) in the metric |dx| / rho, cosh delta = (|e|^2 + r_c^2) / (2 r_c rho)."""
    w, th0, rc2, d0, d1, edge = sw[3:6], sw[6], sw[8], sw[11], sw[12], sw[13]
    rc = math.sqrt(rc2)
    span = d1 - d0
    rho = np.sqrt(np.maximum(rho2, 0.0))
    on = rho > 1e-12 * rc
    rs = np.where(on, rho, 1.0)
    u = ((rs - rc) ** 2 + z * z) / (2.0 * rc * rs)
    delta = 2.0 * np.arcsinh(np.sqrt(0.5 * u))
    sh = np.sqrt(u * (u + 2.0))
    t = np.where(on, (delta - d0) / span, 1.0)
    h, dh = ramp_numpy(t, edge)
    th = th0 * h
    if not want_grad:
        return th, None
    # grad theta = theta0 h' / span grad cosh(delta) / sinh(delta); near the centre
    # h' / sinh(delta) = -s (delta - delta0) / (edge span sinh(delta)), delta / sinh -> 1
    ratio = np.where(sh > 1e-12, (delta - d0) / np.where(sh > 1e-12, sh, 1.0), 1.0)
    f = np.where(
        t < edge,
        -ratio / ((1.0 - edge) * edge * span * span),
        dh / (span * np.where(sh > 0, sh, 1.0)),
    )
    f = np.where(dh != 0.0, f * th0, 0.0)
    a = f * (rs * rs - rc2 - z * z) / (2.0 * rc * rs**3)
    bz = f * z / (rc * rs) - a * z
    return th, a[:, None] * E + bz[:, None] * w


def position_numpy(
    X: np.ndarray,
    M: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    C: np.ndarray,
    W: np.ndarray,
    c2: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) and Jacobians (N, 3, 3) of X (N, 3): the vectorised reference."""
    Y = X @ M.T + b
    J: np.ndarray = np.broadcast_to(M, (X.shape[0], 3, 3)).copy()
    for sw in Sw:
        Y, Jn = swirl_numpy(Y, J, sw)
        J = Jn  # type: ignore[assignment]
    for s in range(C.shape[0]):
        E = Y[:, None, :] - C[s][None, :, :]  # (N, K, 3)
        k = np.exp(-c2[s] * np.einsum("nkj,nkj->nk", E, E))  # (N, K)
        G = (-2.0 * c2[s]) * k[..., None] * E  # gradients of the kernels (N, K, 3)
        D = np.einsum("ka,nkb->nab", W[s], G)
        J = J + D @ J
        Y = Y + k @ W[s]
    return Y, J


def orientation_numpy(
    X: np.ndarray, Q: np.ndarray, P: np.ndarray, Om: np.ndarray, c2: float, q0: np.ndarray
) -> np.ndarray:
    """Psi(X (N, 3), Q (N, 4)) = exp(omega(X)) (x) q0 (x) Q: the vectorised reference."""
    E = X[:, None, :] - P[None, :, :]
    k = np.exp(-c2 * np.einsum("nkj,nkj->nk", E, E))
    omega = k @ Om
    out = quat.mul(quat.from_rotvec(omega), quat.mul(np.broadcast_to(q0, Q.shape), Q))
    return out / np.linalg.norm(out, axis=1, keepdims=True)


# -- the map ----------------------------------------------------------------------------------
class CertifiedMap(Map):
    """`Phi = S_n o ... o S_1 o (M p + b)` with a `Certificate` in `report.certificate`."""

    kind: ClassVar[str] = "cdiff"

    def __init__(
        self,
        *,
        method: str,
        src: np.ndarray,
        dst: np.ndarray,
        report: FitReport,
        M: np.ndarray,
        b: np.ndarray,
        C: np.ndarray,
        W: np.ndarray,
        sigma: np.ndarray,
        orientation: Mapping[str, Any] | None,
        swirls: np.ndarray | None = None,
    ) -> None:
        super().__init__(method=method, src=src, dst=dst, report=report)
        self.Sw = as_swirls(np.zeros((0, SWIRL_COLUMNS)) if swirls is None else swirls)
        self.M = np.ascontiguousarray(M, dtype=float).reshape(3, 3)
        self.b = np.ascontiguousarray(b, dtype=float).reshape(3)
        self.sigma = np.ascontiguousarray(sigma, dtype=float).reshape(-1)
        S = self.sigma.shape[0]
        K = self.src.shape[0]
        self.C = np.ascontiguousarray(C, dtype=float).reshape(S, K if S else 0, 3)
        self.W = np.ascontiguousarray(W, dtype=float).reshape(S, K if S else 0, 3)
        self.c2 = 0.5 / self.sigma**2 if S else np.zeros(0)
        self.Minv = np.linalg.inv(self.M)
        self._ori = None
        if orientation is not None:
            self._ori = (
                np.ascontiguousarray(orientation["centres"], dtype=float).reshape(-1, 3),
                np.ascontiguousarray(orientation["rotvecs"], dtype=float).reshape(-1, 3),
                0.5 / float(orientation["sigma_m"]) ** 2,
                np.ascontiguousarray(orientation["q0"], dtype=float).reshape(4),
                float(orientation["sigma_m"]),
            )
        for a in (self.M, self.b, self.Sw, self.C, self.W, self.c2, self.Minv):
            a.setflags(write=False)

    @property
    def certificate(self) -> Certificate:
        return self.report.certificate

    @property
    def n_steps(self) -> int:
        return int(self.sigma.shape[0])

    @property
    def maps_orientation(self) -> bool:
        return self._ori is not None

    # -- evaluation -----------------------------------------------------------------------
    def _eval(self, P: np.ndarray, want_jac: bool) -> tuple[np.ndarray, np.ndarray]:
        if not _kernels.enabled():
            return position_numpy(P, self.M, self.b, self.Sw, self.C, self.W, self.c2)
        P = np.ascontiguousarray(P, dtype=float)
        Y = np.empty_like(P)
        J = np.empty((P.shape[0] if want_jac else 0, 3, 3))
        _kernels.cdiff().eval_points(
            P, self.M, self.b, self.Sw, self.C, self.W, self.c2, want_jac, Y, J
        )
        return Y, J

    def _position(self, P: np.ndarray) -> np.ndarray:
        return self._eval(P, False)[0]

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        return self._eval(P, True)[1]

    def _orientation(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        if self._ori is None:
            return Q
        cen, om, c2, q0, _ = self._ori
        if not _kernels.enabled():
            return orientation_numpy(P, Q, cen, om, c2, q0)
        out = np.empty((P.shape[0], 4))
        _kernels.cdiff().eval_orientation(
            np.ascontiguousarray(P, dtype=float),
            np.ascontiguousarray(Q, dtype=float),
            cen,
            om,
            c2,
            q0,
            out,
        )
        return out

    def _pose1(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P = p[None, :]
        return self._position(P)[0], self._orientation(P, q[None, :])[0]

    def pose(self, p: Any, wxyz: Any) -> tuple[np.ndarray, np.ndarray]:
        """Mapped position and orientation (w >= 0) of one pose in one compiled call (the
        control loop's hot path), or of many (as `Map.pose`)."""
        if (
            type(p) is np.ndarray
            and type(wxyz) is np.ndarray
            and p.shape == (3,)
            and wxyz.shape == (4,)
            and p.dtype == np.float64
            and wxyz.dtype == np.float64
            and _kernels.enabled()
        ):
            out = np.empty(7)
            args = self._pose_args
            if self.__dict__["_pose_kernel"](p, wxyz, *args, out):
                return out[:3], out[3:]
        return super().pose(p, wxyz)

    @property
    def _pose_args(self) -> tuple[Any, ...]:
        args = self.__dict__.get("_pose_args_cache")
        if args is None:
            if self._ori is None:
                cen, om, c2, q0 = np.zeros((0, 3)), np.zeros((0, 3)), 1.0, np.array([1.0, 0, 0, 0])
            else:
                cen, om, c2, q0, _ = self._ori
            args = (
                self.M,
                self.b,
                self.Sw,
                self.C,
                self.W,
                self.c2,
                cen,
                om,
                c2,
                q0,
                self._ori is not None,
            )
            self.__dict__["_pose_args_cache"] = args
            self.__dict__["_pose_kernel"] = _kernels.cdiff().pose_one
        return args

    def reference(self, P: np.ndarray, Q: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """The numpy reference: (positions (N, 3), Jacobians (N, 3, 3)[, orientations (N, 4)])."""
        P = np.asarray(P, dtype=float).reshape(-1, 3)
        Y, J = position_numpy(P, self.M, self.b, self.Sw, self.C, self.W, self.c2)
        if Q is None:
            return Y, J
        Q = quat.normalize(np.asarray(Q, dtype=float).reshape(-1, 4))
        if self._ori is None:
            return Y, J, Q
        cen, om, c2, q0, _ = self._ori
        return Y, J, orientation_numpy(P, Q, cen, om, c2, q0)

    def inverse_position(
        self, p_hat: Any, *, p0: Any = None, max_iterations: int = 100
    ) -> np.ndarray:
        """The primary position(s) mapped to `p_hat`, step by step in reverse order.

        Every step is a contraction-perturbed identity (the certificate), so each step's
        preimage is unique and found by Newton with a fixed-point fallback; the whole map is
        onto R^3, so every `p_hat` has exactly one preimage. `p0` is accepted for interface
        compatibility and ignored.
        """
        Y, single = validate.as_points("p_hat", p_hat)
        validate.count("max_iterations", max_iterations, minimum=1)
        X = np.empty_like(Y)
        tol = 1e-13
        kern = _kernels.cdiff() if _kernels.enabled() else _kernels.python(_kernels.cdiff())
        failed = kern.invert_points(
            np.ascontiguousarray(Y),
            self.Minv,
            self.b,
            self.Sw,
            self.C,
            self.W,
            self.c2,
            tol,
            int(max_iterations),
            X,
        )
        res = np.linalg.norm(self._position(X) - Y, axis=1)
        if failed or not (res <= self.inverse_tol_m).all():
            # polish with the generic damped Newton (quadratic near the solution)
            return super().inverse_position(Y[0] if single else Y, p0=X[0] if single else X)
        return X[0] if single else X

    # -- serialisation --------------------------------------------------------------------
    def _params(self) -> dict[str, Any]:
        ori = None
        if self._ori is not None:
            cen, om, _, q0, sig = self._ori
            ori = {
                "centres": cen.tolist(),
                "rotvecs": om.tolist(),
                "sigma_m": sig,
                "q0": q0.tolist(),
            }
        return {
            "M": self.M.tolist(),
            "b": self.b.tolist(),
            "centres": self.C.tolist(),
            "weights": self.W.tolist(),
            "sigma_m": self.sigma.tolist(),
            "swirls": self.Sw.tolist(),
            "orientation": ori,
            "certificate": self.certificate.to_dict(),
        }

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> CertifiedMap:
        try:
            cert = Certificate.from_dict(params["certificate"])
            report = dataclasses.replace(envelope.pop("report"), certificate=cert)
            m = cls(
                report=report,
                M=np.asarray(params["M"], dtype=float),
                b=np.asarray(params["b"], dtype=float),
                C=np.asarray(params["centres"], dtype=float),
                W=np.asarray(params["weights"], dtype=float),
                sigma=np.asarray(params["sigma_m"], dtype=float),
                orientation=params.get("orientation"),
                swirls=as_swirls(params.get("swirls", [])),
                **envelope,
            )
        except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
            raise MappingError(f"d: malformed cdiff parameters ({exc})") from None
        if not cert.valid or not (
            np.isfinite(m.M).all()
            and np.isfinite(m.W).all()
            and (m.sigma > 0).all()
            and np.isfinite(m.Sw).all()
            and len(cert.swirl_gradient_bounds) == m.Sw.shape[0]
            and len(cert.step_lipschitz) == m.n_steps
            # the swirls' bounds are closed forms of their parameters: they must agree
            and all(
                math.isclose(b, swirl_gradient_bound(sw), rel_tol=1e-9)
                for b, sw in zip(cert.swirl_gradient_bounds, m.Sw, strict=True)
            )
        ):
            raise MappingError("d: the cdiff certificate or parameters are invalid")
        return m


def warmup() -> float:
    """Compile (or load from numba's on-disk cache) every cdiff kernel by fitting and
    evaluating a small map; returns the seconds it took. Call it at start-up so that the
    first fit or pose of a control loop never waits for the compiler."""
    t0 = time.perf_counter()
    if _kernels.enabled():
        src = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
        dst = src[[1, 0, 2, 3]] + 0.01
        q = np.array([[1.0, 0, 0, 0]] * 4)
        m = fit_cdiff(src, dst, q, q)
        m.pose(np.zeros(3), np.array([1.0, 0, 0, 0]))
        m.inverse_position(m.position(src))
        m.jacobian(src)
        m.orientation(src, q)
    return time.perf_counter() - t0


# -- fitting ----------------------------------------------------------------------------------
def _similarity(P: np.ndarray, G: np.ndarray, scale: bool) -> tuple[np.ndarray, np.ndarray]:
    """Best rotation (det +1) [and scale] in least squares (Umeyama), any K >= 1."""
    mp, mg = P.mean(0), G.mean(0)
    X, Y = P - mp, G - mg
    var = float((X**2).sum())
    if P.shape[0] < 2 or var <= 0:
        return np.eye(3), mg - mp
    U, S, Vt = np.linalg.svd(Y.T @ X)
    d = np.ones(3)
    if np.linalg.det(U @ Vt) < 0:
        d[2] = -1.0
    R = U @ np.diag(d) @ Vt
    s = float((S * d).sum() / var) if scale else 1.0
    if not (s > 0 and math.isfinite(s)):
        s = 1.0
    M = s * R
    return M, mg - M @ mp


#: the kernel widths `width="auto"` tries
_AUTO_WIDTHS = (1.0, 0.5, 0.75, 1.5)


def _trimmed_rigid(P: np.ndarray, G: np.ndarray, drop: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The rigid fit of the keypoints without the `drop` worst-fitting ones (twice: fit all,
    drop the worst, refit)."""
    M, b = _similarity(P, G, scale=False)
    keep = np.arange(P.shape[0])
    for _ in range(2):
        r = ((P @ M.T + b - G) ** 2).sum(1)
        keep = np.sort(np.argsort(r)[: P.shape[0] - drop])
        M, b = _similarity(P[keep], G[keep], scale=False)
    return M, b


#: the most keypoints for which every swap hypothesis is fitted (K (K - 1) / 2 rigid fits)
_SWAP_MAX_K = 32
#: a swap hypothesis is used when it leaves at most this fraction of the rigid fit's residual
_SWAP_GAIN = 0.5


def _swap_rigid(P: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """The rigid motion that best explains G as P with two keypoints swapped: for every pair
    (i, j), the least-squares rotation and shift of P onto G with G_i and G_j exchanged; the
    pair with the lowest residual, (M, b, i, j). None when K is outside 5.._SWAP_MAX_K or
    no swap halves the squared residual of the plain rigid fit (nothing looks swapped)."""
    K = P.shape[0]
    if not 5 <= K <= _SWAP_MAX_K:
        return None
    # pair 0 is (0, 0): no swap
    I, J = (np.concatenate([[0], ix]) for ix in np.triu_indices(K, 1))
    n = len(I)
    Gs = np.broadcast_to(G, (n, K, 3)).copy()
    r = np.arange(n)
    Gs[r, I], Gs[r, J] = G[J], G[I]
    mp = P.mean(0)
    X = P - mp
    mg = G.mean(0)  # a swap leaves the centroid as it is
    H = np.einsum("nka,kb->nab", Gs - mg, X)  # (n, 3, 3)
    U, _, Vt = np.linalg.svd(H)
    d = np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)
    U[:, :, 2] *= d[:, None]
    R = U @ Vt  # (n, 3, 3)
    res = ((np.einsum("nab,kb->nka", R, X) + mg - Gs) ** 2).sum((1, 2))
    k = 1 + int(np.argmin(res[1:]))
    if not res[k] < _SWAP_GAIN * res[0]:
        return None
    return R[k], mg - R[k] @ mp, int(I[k]), int(J[k])


def _least_squares_affine(P: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The least-squares affine map when it is well-posed and orientation-preserving."""
    if P.shape[0] < 4:
        return None
    mp, mg = P.mean(0), G.mean(0)
    X, Y = P - mp, G - mg
    sv = np.linalg.svd(X, compute_uv=False)
    if sv[2] < 1e-3 * sv[0]:
        return None  # (nearly) coplanar: the affine fit is rank-deficient
    Mt, *_ = np.linalg.lstsq(X, Y, rcond=None)
    M = Mt.T
    if np.linalg.det(M) <= 0:
        return None
    return M, mg - M @ mp


def _nn_scale(Q: np.ndarray) -> float:
    """Median nearest-neighbour distance of the points (the kernel width's unit)."""
    D = np.sqrt(((Q[:, None, :] - Q[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(D, np.inf)
    return float(np.median(D.min(1)))


def _interpolate(Kmat: np.ndarray, R: np.ndarray, tol_m: float, chol: Any) -> np.ndarray:
    """Weights W with Kmat W = R, leaving out the ill-conditioned modes that carry (almost)
    none of the residual.

    Nearly coincident keypoints with consistent goals make Kmat nearly singular; exact weights
    would then be huge and cancelling (steep, and hard to certify) only to move the pair
    apart by far less than the tolerance. When Cholesky meets a pivot below 1e-4 (a nearly
    dependent kernel), the eigen-decomposition is used instead, and a mode whose eigenvalue is
    below 1e-4 of the largest and whose residual content is below tol_m / 2 is dropped: the
    residual keeps at most that much, and the next step (or the stopping test) deals with it.
    """
    W = np.empty_like(R)
    if chol(Kmat, R, W) > 1e-4:
        return W
    lam, V = np.linalg.eigh(Kmat)
    C = V.T @ R  # (K, 3): the residual in the eigenbasis
    keep = (lam > 1e-4 * lam[-1]) | (np.sqrt((C**2).sum(1)) > 0.5 * tol_m)
    keep &= lam > 1e-14 * lam[-1]
    return V @ (np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)[:, None] * C)


@dataclasses.dataclass
class _Steps:
    M: np.ndarray
    b: np.ndarray
    Sw: np.ndarray
    C: list[np.ndarray]
    W: list[np.ndarray]
    sigma: list[float]
    L: list[float]
    seen: list[float]
    converged: bool


def _fit_steps(
    P: np.ndarray,
    G: np.ndarray,
    M: np.ndarray,
    b: np.ndarray,
    Sw: np.ndarray,
    *,
    width: float,
    mu: float,
    tol_m: float,
    max_iterations: int,
    bound: Any,
    chol: Any,
) -> _Steps:
    """Interpolating steps after the affine part until every keypoint is within tol_m.

    `bound(Q, W, sigma) -> (upper, seen)` bounds the Lipschitz constant of a step (the
    certified branch and bound, or a sampled estimate when only ranking candidates).
    """
    Q = P @ M.T + b
    for sw in Sw:
        Q = swirl_numpy(Q, None, sw)[0]
    out = _Steps(M, b, Sw, [], [], [], [], [], False)
    K = P.shape[0]
    for _ in range(max_iterations + 1):
        R = G - Q
        err = float(np.sqrt((R**2).sum(1)).max())
        if err <= tol_m:
            out.converged = True
            break
        if len(out.sigma) == max_iterations or K < 2:
            break
        sigma = width * _nn_scale(Q)
        if not (sigma > 1e-7 and math.isfinite(sigma)):
            break  # keypoints met (only possible with the sampled, uncertified bound)
        D2 = ((Q[:, None, :] - Q[None, :, :]) ** 2).sum(-1)
        Kmat = np.exp(-D2 / (2.0 * sigma**2))
        try:
            Wt = _interpolate(Kmat, R, tol_m, chol)
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(Wt).all():
            break
        Ub, seen = bound(np.ascontiguousarray(Q), np.ascontiguousarray(Wt), sigma)
        t = 1.0 if Ub <= mu else mu / Ub
        if t < _MIN_STEP or (t < 0.5 and Ub > _MAX_LOOSENESS * seen):
            # the bound is too loose (ill-conditioned weights) for steps of a useful size:
            # abandon this candidate (the caller tries the next one)
            break
        W = t * Wt
        out.C.append(Q.copy())
        out.W.append(W)
        out.sigma.append(sigma)
        out.L.append(min(Ub, mu) if t == 1.0 else mu)
        out.seen.append(t * seen)
        # the keypoints where the step really sends them (not the ideal Q + t R)
        Q = Q + Kmat @ W
    return out


def _certified_fast(kern, P, G, Mb, w, *, mu, tol_m, max_iterations, rel_tol) -> _Steps | None:
    """`_fit_steps` with the certified bound in one compiled call
    (`_kernels_cdiff.fit_steps`), or None when it needs the numpy path (a nearly singular
    kernel matrix, or more than `_RANK_STEPS` steps)."""
    M, b, Sw = Mb
    K = P.shape[0]
    n = min(max_iterations, _RANK_STEPS)
    Cb, Wb = np.empty((n, K, 3)), np.empty((n, K, 3))
    sb, Lb, seenb = np.empty(n), np.empty(n), np.empty(n)
    status, S, conv = kern.fit_steps(
        _frame_points(P, M, b, Sw),
        np.ascontiguousarray(G),
        float(w),
        mu,
        tol_m,
        max_iterations,
        _MIN_STEP,
        True,
        _MAX_LOOSENESS,
        rel_tol,
        _MAX_BOXES,
        Cb,
        Wb,
        sb,
        Lb,
        seenb,
    )
    if status:
        return None
    return _Steps(
        M,
        b,
        Sw,
        list(Cb[:S]),
        list(Wb[:S]),
        sb[:S].tolist(),
        Lb[:S].tolist(),
        seenb[:S].tolist(),
        bool(conv),
    )


def _build(
    P: np.ndarray,
    G: np.ndarray,
    st: _Steps,
    rel_tol: float,
    report: FitReport,
    orientation: Mapping[str, Any] | None,
) -> CertifiedMap:
    K = P.shape[0]
    S = len(st.sigma)
    cert = make_certificate(st.M, st.Sw, np.array(st.L), np.array(st.seen), rel_tol)
    return CertifiedMap(
        method="cdiff",
        src=P,
        dst=G,
        report=dataclasses.replace(report, certificate=cert),
        M=st.M,
        b=st.b,
        C=np.array(st.C).reshape(S, K, 3) if S else np.zeros((0, K, 3)),
        W=np.array(st.W).reshape(S, K, 3) if S else np.zeros((0, K, 3)),
        sigma=np.array(st.sigma),
        orientation=orientation,
        swirls=st.Sw,
    )


def _swirl_axes(
    Q: np.ndarray, G: np.ndarray, i: int, j: int, n_psi: int = 12
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray] | None:
    """The rotations about the midpoint o of keypoints i and j that turn their difference onto
    their goals' difference, over the free turn psi about the difference (n_psi values):
    (o (3,), unit difference (3,), half distance r0, unit axes (P, 3), angles (P,)), or None
    when the keypoints coincide or no turn is needed."""
    u = Q[i] - Q[j]
    d = float(np.linalg.norm(u))
    if d <= 0:
        return None
    uh = u / d
    q_min = quat.from_rotvec(quat.rotation_between(u, G[i] - G[j]))
    # q = q_min (x) (cos(psi / 2), sin(psi / 2) uh) written out (quat.mul), as rotation
    # vectors (quat.to_rotvec: the representative with w >= 0)
    a0, av = q_min[0], q_min[1:]
    c, s = (_PSI_COS, _PSI_SIN) if n_psi == 12 else _psi_table(n_psi)
    qw = a0 * c - (av @ uh) * s
    qv = np.outer(s, a0 * uh + _cross(av, uh)) + np.outer(c, av)
    qv *= np.where(qw < 0.0, -1.0, 1.0)[:, None]
    sv = np.sqrt((qv * qv).sum(1))
    angle = 2.0 * np.arctan2(sv, np.abs(qw))
    ok = sv > 1e-12
    rv = qv * np.where(ok, angle / np.where(ok, sv, 1.0), 2.0)[:, None]
    ang = np.sqrt((rv * rv).sum(1))
    ok = ang > 1e-6
    if not ok.any():
        return None
    rv, ang = rv[ok], ang[ok]
    return 0.5 * (Q[i] + Q[j]), uh, 0.5 * d, rv / ang[:, None], ang


_PSI = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
_PSI_COS, _PSI_SIN = np.cos(0.5 * _PSI), np.sin(0.5 * _PSI)


def _psi_table(n: int) -> tuple[np.ndarray, np.ndarray]:
    psi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.cos(0.5 * psi), np.sin(0.5 * psi)


#: turns psi tried for hyperbolic swirls (cheap to score: distances only)
_HYP_PSI = 48
#: the hyperbolic profile's quadratic ends, as a fraction of its ramp (slope 1 / (1 - edge))
_HYP_EDGE = 0.05
#: the widest hyperbolic ramp (delta1 - delta0) when no other keypoint limits it
_HYP_MAX_SPAN = 4.0
#: the farthest a hyperbolic swirl reaches from its axis, in units of the keypoints' extent
_HYP_REACH = 1.5
#: the swirl family `_uncrossing_swirls` uses for K >= _HYP_MIN_K: "hyperbolic" (the ring
#: swirl only when no hyperbolic one fits) or "ring" (the previous default, for comparison)
_FAMILY = "hyperbolic"
_HYP_MIN_K = 4


def _hyperbolic_swirl(
    Q: np.ndarray, G: np.ndarray, i: int, j: int
) -> tuple[np.ndarray, float] | None:
    """The hyperbolic swirl about the midpoint of keypoints i and j that turns their
    difference onto their goals' difference, and its predicted gradient.

    theta = theta0 on the hyperbolic disc (in the half-plane (rho, z) with the metric
    |dx| / rho) through both keypoints and falls linearly in hyperbolic distance to 0 at the
    nearest other keypoint, which stays where it is: the shear rho |grad theta| is then the
    constant theta0 / ((1 - edge) (delta1 - delta0)), the least any profile of this family can
    have (rho |grad delta| = 1), and the closest other keypoint in that metric sets it. Near
    the axis the metric is long, so an axis through (or near) other keypoints lets the ramp
    be wide. Over the turn psi about the difference (`_HYP_PSI` values), the candidate with
    the lowest predicted gradient (its exact sup ||J|| times the Lipschitz lower bound of what
    remains) is taken; None when no turn keeps the other keypoints off its disc.
    """
    axes = _swirl_axes(Q, G, i, j, _HYP_PSI)
    if axes is None:
        return None
    o, uh, r0, w, ang = axes
    zi = r0 * (w @ uh)  # (P,) the keypoints' height along each axis (+-)
    rc2 = np.maximum(r0 * r0 - zi * zi, 1e-12 * r0 * r0)  # (P,) their distance^2 from it
    rc = np.sqrt(rc2)
    # delta0: the keypoints' distance from the disc's centre (rc, 0)
    d0 = 2.0 * np.arcsinh(np.sqrt(0.25 * zi * zi / rc2))
    # the disc reaches rho = r_c e^delta1 from the axis: keep it within _HYP_REACH times the
    # keypoints' extent, so what lies far from every keypoint is left to the affine part
    ext = float(np.sqrt(((Q.max(0) - Q.min(0)) ** 2).sum()))
    d1 = np.minimum(d0 + _HYP_MAX_SPAN, np.log(np.maximum(_HYP_REACH * ext / rc, 1.0)))
    others = np.array([k for k in range(Q.shape[0]) if k not in (i, j)], dtype=int)
    if others.size:
        E = Q[others] - o  # (M, 3)
        z = E @ w.T  # (M, P)
        rho = np.sqrt(np.maximum((E * E).sum(1)[:, None] - z * z, 0.0))
        u = ((rho - rc) ** 2 + z * z) / (2.0 * rc * np.maximum(rho, 1e-300))
        d1 = np.minimum(2.0 * np.arcsinh(np.sqrt(0.5 * u)).min(0), d1)
    ok = d1 > d0 + 1e-3
    if not ok.any():
        return None
    g = shear_norm(_ramp_shear(ang, d0, np.where(ok, d1, d0 + 1.0), _HYP_EDGE))
    # what remains: keypoints i and j turned rigidly, the others unmoved
    Y = np.broadcast_to(Q, (len(ang), *Q.shape)).copy()
    for k in (i, j):
        e = Q[k] - o
        c, sn = np.cos(ang)[:, None], np.sin(ang)[:, None]
        Y[:, k] = o + c * e + sn * _cross(w, e) + (1 - c) * (w @ e)[:, None] * w
    score = np.where(ok, g * _frame_rest(Y, G), np.inf)
    n = int(np.argmin(score))
    sw = np.zeros(SWIRL_COLUMNS)
    sw[:3], sw[3:6], sw[6], sw[8] = o, w[n], ang[n], rc2[n]
    sw[11], sw[12], sw[13] = d0[n], d1[n], _HYP_EDGE
    return sw, float(score[n])


def _ring_or_hyperbolic(Q: np.ndarray, G: np.ndarray, i: int, j: int) -> np.ndarray | None:
    if _FAMILY == "hyperbolic":
        hyp = _hyperbolic_swirl(Q, G, i, j)
        if hyp is not None:
            return hyp[0]
    return _ring_swirl(Q, G, i, j)


def _best_swirl(Q: np.ndarray, G: np.ndarray, i: int, j: int) -> np.ndarray | None:
    """The swirl about the midpoint of keypoints i and j that aligns their difference with
    their goals' difference, choosing the remaining freedom (a turn psi about the difference
    itself: 12 values), the radial width (`_SWIRL_WIDTHS`) and the slab (`_SWIRL_SLABS`) to
    leave the keypoints as close to their goals as possible (least squares)."""
    axes = _swirl_axes(Q, G, i, j)
    if axes is None:
        return None
    o, _, r0, w, th0 = axes
    c2s = 0.5 / (np.asarray(_SWIRL_WIDTHS) * r0) ** 2  # (Wd,)
    cz = c2s[:, None] * np.asarray(_SWIRL_SLABS)[None, :]  # (Wd, Z)
    E = Q - o  # (K, 3)
    r2 = (E**2).sum(1)
    z = E @ w.T  # (K, P)
    z = z.T[:, None, None, :]  # (P, 1, 1, K)
    rho2 = r2 - z**2
    th = th0[:, None, None, None] * np.exp(
        -c2s[None, :, None, None] * (rho2 - r0 * r0) - cz[None, :, :, None] * z**2
    )  # (P, Wd, Z, K)
    c, sn = np.cos(th)[..., None], np.sin(th)[..., None]
    wx = _cross(w[:, None, :], E[None, :, :])[:, None, None]  # (P, 1, 1, K, 3)
    wv = w[:, None, None, None, :]
    RE = c * E + sn * wx + (1 - c) * z[..., None] * wv
    cost = ((G - o - RE) ** 2).sum((-1, -2))  # (P, Wd, Z)
    a, b, k = np.unravel_index(np.argmin(cost), cost.shape)
    return np.concatenate([o, w[a], [th0[a], c2s[b], r0 * r0, cz[b, k], 0.0, 0.0, 0.0, 0.0]])


#: ring swirls: radial and axial Gaussian widths tried, in units of the swirl's radius
_RING_WIDTHS = (0.5, 0.7, 1.0)
#: c_rho tried, in units of c_q r0^2 (0: a symmetric ring; 2: flat from the axis to the ring)
_RING_LIFTS = (0.0, 2.0)


def _swirl_bounds(th0, c_rho, r02, c_z, c_q):
    """`swirl_gradient_bound` vectorised over arrays of ring parameters (c_q > 0)."""
    h = c_rho * c_rho / (4.0 * c_q)
    k = r02 - c_rho / (2.0 * c_q)
    radial = 2.0 * c_q * (1.0 / (c_q * math.e) + np.abs(k) / np.sqrt(2.0 * c_q * math.e))
    rho_max = np.sqrt(np.maximum(k, 0.0)) + (4.0 * c_q * math.e) ** -0.25
    axial = c_z / np.sqrt(2.0 * c_z * math.e) * rho_max
    return 1.0 + 2.0 * np.abs(th0) * np.exp(h) * (radial + axial)


def _swirl_sampled(th0, c_rho, r02, c_z, c_q, r0):
    """The largest ||J|| of swirls (arrays of parameters) sampled over the half-plane (rho, z)
    around the ring of radius r0: J is a rotation times a shear of size s = rho |grad theta|,
    so ||J|| = s / 2 + sqrt(1 + s^2 / 4). An estimate for ranking, not a bound."""
    rho = (np.linspace(0.0, 3.0, 9) * r0)[:, None]
    z = (np.linspace(0.0, 2.5, 7) * r0)[None, :]
    th0, c_rho, r02, c_z, c_q = (
        np.asarray(a, dtype=float)[..., None, None] for a in (th0, c_rho, r02, c_z, c_q)
    )
    dl = rho**2 - r02
    th = np.abs(th0) * np.exp(-c_rho * dl - c_q * dl * dl - c_z * z**2)
    ar = c_rho + 2.0 * c_q * dl
    return shear_norm((2.0 * th * rho * np.sqrt((ar * rho) ** 2 + (c_z * z) ** 2)).max((-1, -2)))


def _frame_rest(Y: np.ndarray, G: np.ndarray) -> np.ndarray:
    """max_kl |G_k - G_l| / |Y_k - Y_l| over the last two axes' keypoints (..., K, 3): the
    Lipschitz lower bound of what the steps must still do."""
    dy = np.sqrt(((Y[..., :, None, :] - Y[..., None, :, :]) ** 2).sum(-1))
    dg = np.sqrt(((G[:, None, :] - G[None, :, :]) ** 2).sum(-1))
    off = ~np.eye(G.shape[0], dtype=bool)
    return (dg[off] / np.maximum(dy[..., off], 1e-12)).max(-1)


def _ring_candidates(Q: np.ndarray, G: np.ndarray, i: int, j: int) -> dict[str, Any] | None:
    """The ring swirls `_ring_swirl` chooses from: centre o, axes w (P, 3), the radius r0 and
    the parameters th0, c_rho, r02, c_z, c_q as contiguous (P, A, B, L) arrays (turn psi,
    radial width, axial width, lift)."""
    axes = _swirl_axes(Q, G, i, j)
    if axes is None:
        return None
    o, uh, r0, w, ang = axes
    zi = r0 * (w @ uh)  # (P,) the keypoints' height along the axis (+-)
    R2 = np.maximum(r0 * r0 - zi * zi, 1e-12 * r0 * r0)  # the ring's radius^2
    wr = np.asarray(_RING_WIDTHS)
    # Gaussian in rho of width s r0 about the ring: D ~ 2 r0 (rho - r0)
    cq = 0.5 / (2.0 * r0 * wr * r0) ** 2  # (A,)
    cz = 0.5 / (wr * r0) ** 2  # (B,)
    lift = np.asarray(_RING_LIFTS)
    shape = (len(ang), len(wr), len(wr), len(lift))
    c_q = np.broadcast_to(cq[None, :, None, None], shape)
    c_z = np.broadcast_to(cz[None, None, :, None], shape)
    r02 = np.broadcast_to(R2[:, None, None, None], shape)
    c_rho = lift[None, None, None, :] * c_q * r02
    th0 = ang[:, None, None, None] * np.exp(c_z * zi[:, None, None, None] ** 2)
    return {
        "o": o,
        "w": np.ascontiguousarray(w),
        "r0": r0,
        **{
            k: np.ascontiguousarray(v, dtype=float)
            for k, v in (("th0", th0), ("c_rho", c_rho), ("r02", r02), ("c_z", c_z), ("c_q", c_q))
        },
    }


def _ring_scores_numpy(Q: np.ndarray, G: np.ndarray, rc: Mapping[str, Any]) -> np.ndarray:
    """The predicted gradient (P, A, B, L) of the ring swirls `rc` (`_ring_candidates`): the
    swirl's sampled ||J|| times the Lipschitz lower bound of what remains (the keypoints
    after the swirl to their goals). The reference of `_kernels_cdiff.ring_scores`."""
    o, w = rc["o"], rc["w"]
    th0, c_rho, r02, c_z, c_q = (rc[k] for k in ("th0", "c_rho", "r02", "c_z", "c_q"))
    E = Q - o  # (K, 3)
    z = (E @ w.T).T  # (P, K)
    rho2 = (E**2).sum(1)[None, :] - z**2
    dl = rho2[:, None, None, None, :] - r02[..., None]
    th = th0[..., None] * np.exp(
        -c_rho[..., None] * dl
        - c_q[..., None] * dl * dl
        - c_z[..., None] * z[:, None, None, None, :] ** 2
    )  # (P, A, B, L, K)
    c, sn = np.cos(th)[..., None], np.sin(th)[..., None]
    wx = _cross(w[:, None, :], E[None, :, :])[:, None, None, None]  # (P, 1, 1, 1, K, 3)
    wv = w[:, None, None, None, None, :]
    RE = c * E + sn * wx + (1 - c) * z[:, None, None, None, :, None] * wv
    Y = o + RE  # (..., K, 3)
    rest = _frame_rest(Y, G)  # (P, A, B, L)
    return _swirl_sampled(th0, c_rho, r02, c_z, c_q, rc["r0"]) * rest


def _ring_swirl(Q: np.ndarray, G: np.ndarray, i: int, j: int) -> np.ndarray | None:
    """The ring swirl about the midpoint of keypoints i and j that turns their difference onto
    their goals' difference: theta is largest on the circle through both keypoints (flat
    there) and falls off in rho^2 and z (`swirl_numpy`, c_q > 0), so the keypoints turn
    rigidly and the shear sits between them and their neighbours. Over the free turn psi about
    the difference (12 values), the widths (`_RING_WIDTHS`) and the lift (`_RING_LIFTS`), the
    candidate with the lowest predicted gradient is taken: its sampled gradient times the
    Lipschitz lower bound of what remains (the keypoints after the swirl to their goals).
    """
    if not _kernels.enabled():
        rc = _ring_candidates(Q, G, i, j)
        if rc is None:
            return None
        th0 = rc["th0"]
        score = _ring_scores_numpy(Q, G, rc)
        n = np.unravel_index(np.argmin(score), score.shape)
        return np.concatenate(
            [
                rc["o"],
                rc["w"][n[0]],
                [th0[n], rc["c_rho"][n], rc["r02"][n], rc["c_z"][n], rc["c_q"][n], 0, 0, 0],
            ]
        )
    # compiled: the same candidates and scores, in two calls
    axes = _swirl_axes(Q, G, i, j)
    if axes is None:
        return None
    o, uh, r0, w, ang = axes
    kern = _kernels.cdiff()
    prm = np.empty((len(ang) * len(_RING_WIDTHS) ** 2 * len(_RING_LIFTS), 5))
    kern.ring_candidates(o, uh, r0, w, ang, _RING_WIDTHS_A, _RING_LIFTS_A, prm)
    score = np.empty(prm.shape[0])
    kern.ring_scores(Q, G, o, w, *prm.T.copy(), r0, score)
    n = int(np.argmin(score))
    return np.concatenate([o, w[n // (prm.shape[0] // len(ang))], prm[n], np.zeros(3)])


_RING_WIDTHS_A = np.asarray(_RING_WIDTHS, dtype=float)
_RING_LIFTS_A = np.asarray(_RING_LIFTS, dtype=float)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcasting), without np.cross's per-call overhead."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def _uncrossing_swirls(
    Q: np.ndarray, G: np.ndarray, max_swirls: int = 3, first: tuple[int, int] | None = None
) -> np.ndarray:
    """Swirls (n, 14) that keep keypoints from (nearly) colliding on their way to the goals.

    The steps move every keypoint along the straight line to its goal; when two lines nearly
    meet at the same time (two keypoints swapped, or turned about each other), the map must
    squeeze them past each other: steep. Before the steps, a swirl about the midpoint of the
    worst such pair (or of `first`, a known swapped pair) turns the circle through both
    keypoints (about an axis w through the midpoint) by the rotation that aligns their
    difference with their goals' difference; every circle about the axis turns rigidly, so
    det J = 1 and the inverse is the opposite swirl. K >= _HYP_MIN_K: the hyperbolic swirl
    (`_hyperbolic_swirl`; the ring swirl `_ring_swirl` when none fits); fewer keypoints: the
    least-squares axis-Gaussian swirl (`_best_swirl`). Up to max_swirls pairs, worst first.
    """
    out = []
    fast = _kernels.enabled()
    if fast:
        kern = _kernels.cdiff()
        G = np.ascontiguousarray(G)
    for n_round in range(max_swirls):
        if n_round == 0 and first is not None:
            i, j = first
        elif fast:
            i, j, sev_ij = kern.crossing_pair(np.ascontiguousarray(Q), G)
            if sev_ij >= _CROSSING:
                break
        else:
            i, j = _crossing_pair_numpy(Q, G)
            if _crossing_severity(Q, G)[i, j] >= _CROSSING:
                break
        # three keypoints: the least-squares axis-Gaussian swirl (no benchmark has K = 3)
        if Q.shape[0] >= _HYP_MIN_K:
            sw = _ring_or_hyperbolic(Q, G, i, j)
        else:
            sw = _best_swirl(Q, G, i, j)
        if sw is None:
            break
        Q = _apply_swirls(Q, sw[None, :])
        out.append(sw)
    return as_swirls(np.array(out))


def _crossing_severity(Q: np.ndarray, G: np.ndarray) -> np.ndarray:
    """(K, K): how close the straight paths of two keypoints to their goals come, relative
    to their distance (inf on the diagonal); the reference of `_kernels_cdiff.crossing_pair`."""
    R = G - Q
    U = Q[:, None, :] - Q[None, :, :]
    V = R[:, None, :] - R[None, :, :]
    vv = (V**2).sum(-1)
    t = np.clip(-(U * V).sum(-1) / np.where(vv > 0, vv, 1.0), 0.0, 1.0)
    dmin = np.sqrt(((U + t[..., None] * V) ** 2).sum(-1))
    scale = np.maximum(np.sqrt((U**2).sum(-1)), np.sqrt(((U + V) ** 2).sum(-1)))
    sev = dmin / np.where(scale > 0, scale, 1.0)
    np.fill_diagonal(sev, np.inf)
    return sev


def _crossing_pair_numpy(Q: np.ndarray, G: np.ndarray) -> tuple[int, int]:
    sev = _crossing_severity(Q, G)
    i, j = np.unravel_index(np.argmin(sev), sev.shape)
    return int(i), int(j)


def _apply_swirls(Q: np.ndarray, Sw: np.ndarray) -> np.ndarray:
    """The points Q (N, 3) moved by the swirls Sw (n, 14), in order."""
    if not _kernels.enabled():
        for sw in Sw:
            Q = swirl_numpy(Q, None, sw)[0]
        return Q
    Q = np.ascontiguousarray(Q, dtype=float)
    Y = np.empty_like(Q)
    none = np.zeros((0, Q.shape[0], 3))
    _kernels.cdiff().eval_points(
        Q, _EYE, _ZERO3, as_swirls(Sw), none, none, np.zeros(0), False, Y, _NO_JAC
    )
    return Y


_EYE = np.eye(3)
_ZERO3 = np.zeros(3)
_NO_JAC = np.empty((0, 3, 3))


def _estimate_points(P: np.ndarray) -> np.ndarray:
    """Where the fit estimates the max gradient: a grid over the keypoints' padded box, the
    keypoints and points around each at a third of the nearest-neighbour distance."""
    lo, hi = P.min(0), P.max(0)
    ext = max(float((hi - lo).max()), 1e-3)
    lo = lo - 0.1 * ext
    hi = hi + 0.1 * ext
    axes = [np.linspace(lo[i], hi[i], _ESTIMATE_GRID) for i in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    if P.shape[0] < 2:
        return np.concatenate([P, X])
    D = np.sqrt(((P[:, None, :] - P[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(D, np.inf)
    r = D.min(1)[:, None, None] / 3.0
    around = (P[:, None, :] + r * np.vstack([np.eye(3), -np.eye(3)])[None]).reshape(-1, 3)
    # keypoints first: the gradient peaks near them, so an abandoned estimate stops early
    return np.ascontiguousarray(np.concatenate([P, around, X]))


def _gradient_estimate(m: CertifiedMap, X: np.ndarray) -> float:
    if _kernels.enabled():
        return float(_kernels.cdiff().max_gradient(X, m.M, m.b, m.Sw, m.C, m.W, m.c2))
    J = m._jacobian(X)
    return float(np.linalg.norm(J, 2, axis=(1, 2)).max())


def _fit_orientation(P: np.ndarray, sq: np.ndarray, dq: np.ndarray, width: float) -> dict[str, Any]:
    """Psi's parameters: q0 = mean keypoint rotation, omega = RBF of what remains (exact)."""
    delta = quat.canonical(quat.mul(dq, quat.conj(sq)))  # (K, 4)
    # the chordal mean (Markley): the top eigenvector of sum q q^T is sign-invariant
    _, vecs = np.linalg.eigh(delta.T @ delta)
    q0 = quat.canonical(vecs[:, -1])
    rest = quat.mul(delta, quat.conj(np.broadcast_to(q0, delta.shape)))
    rv = quat.to_rotvec(rest)  # angles in [0, pi]
    K = P.shape[0]
    sigma = width * _nn_scale(P) if K > 1 else 1.0
    if K > 1:
        D2 = ((P[:, None, :] - P[None, :, :]) ** 2).sum(-1)
        om = np.linalg.solve(np.exp(-D2 / (2.0 * sigma**2)), rv)
    else:
        om = rv
    return {
        "centres": P.tolist(),
        "rotvecs": om.tolist(),
        "sigma_m": float(sigma),
        "q0": q0.tolist(),
    }


def fit_cdiff(
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None = None,
    dst_wxyz: np.ndarray | None = None,
    *,
    tol_m: float = 1e-5,
    max_iterations: int = 100,
    mu: float = 0.9,
    width: float | str = "auto",
    affine: str = "auto",
    max_gradient: float | None = None,
    orientation_width: float = 1.0,
    lipschitz_rel_tol: float = 0.25,
) -> CertifiedMap:
    """Fit the certified map (see the module docstring and `mapping/README.md`).

    Options: `tol_m` largest keypoint error [m] at which the steps stop; `max_iterations`
    most steps; `mu` in (0, 1), the largest certified Lipschitz constant of one step;
    `width` kernel width in units of the keypoints' median nearest-neighbour distance, or
    "auto" (the lowest estimated gradient of 0.5, 0.75, 1 and 1.5); `affine` "similarity",
    "rigid", "affine" (least squares, when orientation-preserving) or "auto" (the best);
    `max_gradient` (None: no limit) the steepest map the operator accepts: if the exact map's
    estimated max gradient exceeds it, the best map under the limit is returned, with its
    residual errors and `details["limited"] = True`; `orientation_width` Psi's kernel width
    (same unit as `width`); `lipschitz_rel_tol` how tight (relative) the certified bound
    must be before a step is scaled down by it.
    """
    t0 = time.perf_counter()
    P, G, sq, dq = validate.common_inputs(src, dst, src_wxyz, dst_wxyz)
    tol_m = validate.positive("tol_m", tol_m)
    max_iterations = validate.count("max_iterations", max_iterations, minimum=1)
    mu = validate.positive("mu", mu, upper=1.0)
    if isinstance(width, str):
        validate.choice("width", width, ("auto",))
        widths = _AUTO_WIDTHS
    else:
        widths = (validate.positive("width", width),)
    affine = validate.choice("affine", affine, _AFFINES)
    limit = None if max_gradient is None else validate.positive("max_gradient", max_gradient)
    orientation_width = validate.positive("orientation_width", orientation_width)
    rel_tol = validate.positive("lipschitz_rel_tol", lipschitz_rel_tol)
    kern = _kernels.cdiff() if _kernels.enabled() else _kernels.python(_kernels.cdiff())
    lip, sample = kern.lipschitz_bound, kern.lipschitz_sample

    def certified(Q: np.ndarray, W: np.ndarray, sigma: float) -> tuple[float, float]:
        upper, seen, _ = lip(Q, W, sigma, rel_tol, mu, _MAX_BOXES)
        # sum_i |W_i| max|grad phi| is always valid: the fallback when the search ran out
        crude = float(np.sqrt((W**2).sum(1)).sum()) * math.exp(-0.5) / sigma * (1 + 1e-12)
        return min(upper, crude), seen

    def sampled(Q: np.ndarray, W: np.ndarray, sigma: float) -> tuple[float, float]:
        v = sample(Q, W, sigma)
        return v, v

    affines: list[tuple[str, tuple[np.ndarray, np.ndarray]]] = []
    if affine in ("similarity", "auto"):
        affines.append(("similarity", _similarity(P, G, scale=True)))
    if affine in ("rigid", "auto") and P.shape[0] >= 2:
        affines.append(("rigid", _similarity(P, G, scale=False)))
    if affine in ("affine", "auto"):
        ls = _least_squares_affine(P, G)
        if ls is not None:
            affines.append(("affine", ls))
        elif affine == "affine":
            affines.append(("similarity", _similarity(P, G, scale=True)))
    if not affines:
        affines.append(("rigid", _similarity(P, G, scale=False)))

    ori = None if sq is None else _fit_orientation(P, sq, dq, orientation_width)
    X = _estimate_points(P)
    blank = FitReport("cdiff", 0.0, 0.0, (), 0, False, 0.0)

    def attempt(goal: np.ndarray, Mb: tuple[np.ndarray, ...], w: float, bound: Any):
        st = None
        if bound is certified and _kernels.enabled():
            st = _certified_fast(
                kern,
                P,
                goal,
                Mb,
                w,
                mu=mu,
                tol_m=tol_m,
                max_iterations=max_iterations,
                rel_tol=rel_tol,
            )
        if st is None:
            st = _fit_steps(
                P,
                goal,
                *Mb,
                width=w,
                mu=mu,
                tol_m=tol_m,
                max_iterations=max_iterations,
                bound=bound,
                chol=kern.chol_solve,
            )
        m = _build(P, G, st, rel_tol, blank, ori)
        return m, st, _gradient_estimate(m, X)

    if P.shape[0] < 3:
        widths = widths[:1]
    elif P.shape[0] > 10 and len(widths) > 1:
        # many keypoints: wide kernels are ill-conditioned and never won in the benchmarks
        widths = tuple(w for w in widths if w <= 1.0)
    swap = _swap_rigid(P, G) if affine == "auto" else None
    if swap is not None:
        # two keypoints look swapped: the rigid motion of that hypothesis, whose first swirl
        # undoes the swap
        affines.append(("swap", swap[:2]))
    elif P.shape[0] >= 5 and affine == "auto":
        # a trimmed rigid fit (without the two keypoints that fit worst, e.g. a swapped pair)
        # lets the swirl undo the swap alone instead of a least-squares compromise
        affines.append(("trimmed", _trimmed_rigid(P, G)))
    # frames: the affine part, with or without the uncrossing swirls (the trimmed and the swap
    # frames only with them), each fitted with every width
    frames = []
    for name, (M0, b0) in affines:
        first = swap[2:] if name == "swap" and swap is not None else None
        Sw = _uncrossing_swirls(P @ M0.T + b0, G, first=first) if P.shape[0] >= 3 else None
        if name not in ("trimmed", "swap"):
            frames.append((name, (M0, b0, np.zeros((0, SWIRL_COLUMNS)))))
        if Sw is not None and Sw.shape[0]:
            frames.append((name + "+swirl", (M0, b0, Sw)))
    cands = [(name, Mb, w) for name, Mb in frames for w in widths]

    # rank the candidates with sampled step bounds (fast), then fit the best one certified;
    # ranked first for the winner only (what cannot win is abandoned early), and again for
    # the runners-up only if the winner's certified fit does not converge (rare)
    def ranking(keep: int) -> list[int]:
        if len(cands) == 1:
            return [0]
        return _rank(
            cands,
            len(widths),
            P,
            G,
            lambda Mb, w: attempt(G, Mb, w, sampled),
            kern,
            mu=mu,
            tol_m=tol_m,
            max_iterations=max_iterations,
            X=X,
            keep=keep,
        )

    order = ranking(1)
    best = None
    tries = 0
    tried: set[int] = set()
    for k in range(_MAX_CERTIFIED_TRIES):
        if k == 1:
            order = ranking(_MAX_CERTIFIED_TRIES)
        if k >= len(order):
            break
        i = order[k]
        if i in tried:
            continue
        tried.add(i)
        name, Mb, w = cands[i]
        tries += 1
        m, st, g_exact = attempt(G, Mb, w, certified)
        if best is None or (not st.converged, g_exact) < (not best[1].converged, best[2]):
            best = (m, st, g_exact, name, Mb, w)
        if st.converged:
            break
    assert best is not None
    m, st, g_exact, name, Mb, w = best

    def attempt_certified(goal, Mb, w):
        return attempt(goal, Mb, w, certified)

    details: dict[str, Any] = {
        "affine": name,
        "width": w,
        "sigma_m": [float(s) for s in st.sigma],
        "gradient_estimate": g_exact,
        "lipschitz_lower_bound": lipschitz_lower_bound(P, G),
        "limited": False,
        "swirls": int(m.Sw.shape[0]),
        "candidates": len(cands),
        "certified_fits": tries,
    }
    message = ""
    if limit is not None and (g_exact > limit or not st.converged):
        m, st, _, g_lim, blend = _limited(P, G, limit, Mb, w, attempt_certified)
        details.update(
            limited=True,
            blend=blend,
            gradient_estimate=g_lim,
            exact_gradient_estimate=g_exact,
            affine=name,
        )
        message = (
            f"an exact map would need a max gradient of about {g_exact:.3g} (estimated), above "
            f"max_gradient={limit:g}; returned the best map under the limit, which moves the "
            f"keypoints {blend:.0%} of the way from the affine fit to their goals"
        )
    elif not st.converged:
        i, j = _steepest_pair(P, G)
        raise MappingError(
            f"src: cdiff cannot interpolate these keypoints within {max_iterations} steps: "
            f"keypoints {i} and {j} are {np.linalg.norm(P[i] - P[j]) * 1e3:.3g} mm apart in src "
            f"but {np.linalg.norm(G[i] - G[j]) * 1e3:.3g} mm in dst, so any exact map needs a "
            f"gradient of at least {details['lipschitz_lower_bound']:.3g}; set max_gradient "
            "for the best map under a limit, or raise max_iterations"
        )
    rep = measured_report(
        m,
        "cdiff",
        G,
        sq,
        dq,
        iterations=m.n_steps,
        converged=st.converged and not details["limited"],
        tol_m=math.inf,
        tol_rad=None,
        t0=t0,
        message=message,
        details=details,
    )
    if rep.error_max_m > tol_m * 1.000001 and not details["limited"]:
        rep = dataclasses.replace(rep, converged=False)
    rep = dataclasses.replace(rep, certificate=m.certificate, fit_s=time.perf_counter() - t0)
    out = CertifiedMap(
        method="cdiff",
        src=P,
        dst=G,
        report=rep,
        M=m.M,
        b=m.b,
        C=m.C,
        W=m.W,
        sigma=m.sigma,
        orientation=ori,
        swirls=m.Sw,
    )
    if not np.isfinite(out._position(P)).all():
        raise MappingError("src: cdiff produced a non-finite map (degenerate keypoints)")
    return out


def _frame_points(P: np.ndarray, M: np.ndarray, b: np.ndarray, Sw: np.ndarray) -> np.ndarray:
    """Where the affine part and the swirls put the keypoints (the steps' start)."""
    return np.ascontiguousarray(_apply_swirls(P @ M.T + b, Sw))


#: most steps the compiled ranking fit holds (a candidate needing more is fitted in numpy)
_RANK_STEPS = 32


def _rank_buffers(K: int, max_iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = min(max_iterations, _RANK_STEPS)
    return np.empty((n, K, 3)), np.empty((n, K, 3)), np.empty(n)


#: K >= 5: frames screened with the first width; only this many get every width (<= 3)
_SCREEN_FRAMES = 2
#: smallest K whose frames are screened (K <= 4: every candidate, as the benchmarks favour)
_SCREEN_MIN_K = 5


def _rank(cands, n_widths, P, G, attempt_sampled, kern, *, mu, tol_m, max_iterations, X, keep):
    """The candidates' indices by (not converged, sampled gradient estimate, index), exact in
    the first `keep` places (<= 3; the rest only in order after them).

    Candidates come as frames x widths (frame-major). What is skipped cannot change the
    first `keep` places: a candidate's estimate is abandoned once it exceeds the keep-th
    best converged estimate so far (`fit_sampled`'s g_stop), and a candidate that does not
    converge then needs none. For K >= `_SCREEN_MIN_K` each frame is first fitted with the
    first width only, and the other widths only for the `_SCREEN_FRAMES` best frames (in the
    benchmarks the winner's frame was always among them).
    """
    bufs = _rank_buffers(P.shape[0], max_iterations)
    starts: dict[int, np.ndarray] = {}
    done: dict[int, tuple[bool, float]] = {}
    conv_g: list[float] = []
    n_keep = max(keep, _SCREEN_FRAMES)  # during the screening, the frames' places count too

    def rank(i: int) -> None:
        _, Mb, w = cands[i]
        res = None
        if _kernels.enabled():
            if id(Mb) not in starts:
                starts[id(Mb)] = _frame_points(P, *Mb)
            stop = conv_g[n_keep - 1] if len(conv_g) >= n_keep else math.inf
            res = _rank_fast(
                kern, starts[id(Mb)], G, Mb, w, mu, tol_m, max_iterations, X, bufs, stop
            )
        if res is None:
            _, st, g = attempt_sampled(Mb, w)
            res = (st.converged, g)
        done[i] = res
        if res[0]:
            bisect.insort(conv_g, res[1])

    def key(i: int) -> tuple[bool, float, int]:
        return (not done[i][0], done[i][1], i)

    n_frames = len(cands) // n_widths
    if P.shape[0] >= _SCREEN_MIN_K and n_widths > 1 and n_frames > _SCREEN_FRAMES:
        firsts = [f * n_widths for f in range(n_frames)]
        for i in firsts:
            rank(i)
        n_keep = keep
        for i in sorted(firsts, key=key)[:_SCREEN_FRAMES]:
            for k in range(1, n_widths):
                rank(i + k)
    else:
        n_keep = keep
        for i in range(len(cands)):
            rank(i)
    return sorted(done, key=key)


def _rank_fast(kern, Q0, G, Mb, w, mu, tol_m, max_iterations, X, bufs, stop=math.inf):
    """(converged, gradient estimate) of the sampled ranking fit of one candidate in one
    compiled call (`_kernels_cdiff.fit_sampled`, equal to `_fit_steps` with the sampled bound
    and `_gradient_estimate`; abandoned above `stop`, see `_rank`), or None when it needs
    the numpy path (a nearly singular kernel matrix, or more steps than the buffers hold)."""
    M, b, Sw = Mb
    status, _, conv, g = kern.fit_sampled(
        Q0, G, float(w), mu, tol_m, max_iterations, _MIN_STEP, X, M, b, as_swirls(Sw), *bufs, stop
    )
    return None if status else (bool(conv), float(g))


def _steepest_pair(P: np.ndarray, G: np.ndarray) -> tuple[int, int]:
    """The keypoint pair (i < j) with the largest |g_i - g_j| / |p_i - p_j|."""
    dp = np.sqrt(((P[:, None, :] - P[None, :, :]) ** 2).sum(-1))
    dg = np.sqrt(((G[:, None, :] - G[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(dp, np.inf)
    i, j = np.unravel_index(np.argmax(dg / dp), dp.shape)
    return int(min(i, j)), int(max(i, j))


def _limited(P, G, limit, Mb, w, attempt):
    """The best map under a gradient limit: bisect the share of the way from the affine fit's
    image of the keypoints to their goals (the affine part is scaled down if it alone is too
    steep; no swirl: the compromise stays close to the affine fit)."""
    M, b = Mb[0], Mb[1]
    none = np.zeros((0, SWIRL_COLUMNS))
    smax = float(np.linalg.svd(M, compute_uv=False)[0])
    if smax > limit:
        c = P.mean(0)
        M = M * (0.999 * limit / smax)
        b = G.mean(0) - M @ c
    base = P @ M.T + b
    lo, hi = 0.0, 1.0
    m, st, g = attempt(base, (M, b, none), w)
    best = (m, st, base, g, 0.0)
    for _ in range(8):
        mid = 0.5 * (lo + hi)
        goal = base + mid * (G - base)
        m, st, g = attempt(goal, (M, b, none), w)
        if g <= limit:
            lo = mid
            best = (m, st, goal, g, mid)
        else:
            hi = mid
    return best
