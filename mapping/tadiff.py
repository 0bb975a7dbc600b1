"""TA-DIFF: Twisted Affine Extended Diffeomorphism (Algorithm 2), then DIFF on the residual.

1. `T` = centroid difference (Algorithm 2 line 1 writes sums; means are what is meant: the
   coordinates are centred on the source keypoints).
2. For every discrete candidate B of Table I (reflections r_x, r_y, r_z in {-1, 1} and twist
   angles phi_t0, theta_t0 in {0, pi}: 32 candidates, or 4 with `reflections=False`), the
   continuous parameters A (scaling a in [0.5, 2], shear s in [0, 1], rotation angles in
   [-pi/2, pi/2]) minimise F_TA (eq. (13)) by a bounded quasi-Newton method with an analytic
   gradient: BFGS on box-free coordinates `A = c + r sin(z)` (plain BFGS, as the paper says,
   cannot keep Table I's ranges), started from the best rigid rotation of the candidate's
   twisted points (clipped into the ranges) and from the identity; compiled with numba.
3. The best candidate's map is the prefix; DIFF compositions (Algorithm 1 with translation
   steps) then bring the keypoints within `tol_m`. `iterations` counts those compositions.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np

from mapping import _kernels, validate
from mapping._compose import compose
from mapping._report import step_map_report
from mapping.diff import DEFAULT_MU, check_common_options
from mapping.steps import StepMap
from mapping.twisted_affine import TWISTS, TwistedAffine, rot_x, rot_y, rot_z, shear
from mapping.twisted_affine import twist as apply_twist

MIN_KEYPOINTS = 3

#: default twist sharpness [1/m] (the paper does not give rho_sig)
DEFAULT_RHO_SIG = 10.0

_LO = np.array([0.5, 0.5, 0.5, 0.0, 0.0, 0.0, -np.pi / 2, -np.pi / 2, -np.pi / 2])
_HI = np.array([2.0, 2.0, 2.0, 1.0, 1.0, 1.0, np.pi / 2, np.pi / 2, np.pi / 2])
_EPS2 = 1e-12  # smoothing of |r| at r = 0 (1e-6 m)

_E = [np.diag(v) for v in np.eye(3)]
_DSH = [
    np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]),
]


def _drot(R: np.ndarray, axis: int) -> np.ndarray:
    """d/da of an elementary rotation matrix R(a) about `axis`: R @ skew(e_axis)."""
    e = np.zeros(3)
    e[axis] = 1.0
    K = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
    return R @ K


def matrix(A: np.ndarray) -> np.ndarray:
    """`R_scaling R_shear R_rotation` of the continuous parameters A (9,)."""
    return np.diag(A[:3]) @ shear(A[3], A[4], A[5]) @ rot_z(A[8]) @ rot_y(A[7]) @ rot_x(A[6])


def _objective(A: np.ndarray, W: np.ndarray, G: np.ndarray) -> tuple[float, np.ndarray]:
    """F_TA and its gradient for centred, twisted, reflected source points W and centred goals G."""
    S = np.diag(A[:3])
    Sh = shear(A[3], A[4], A[5])
    Rz, Ry, Rx = rot_z(A[8]), rot_y(A[7]), rot_x(A[6])
    Rot = Rz @ Ry @ Rx
    ShRot = Sh @ Rot
    M = S @ ShRot
    R = W @ M.T - G
    nr = np.sqrt(np.einsum("ij,ij->i", R, R) + _EPS2)
    K = W.shape[0]
    f = float(nr.mean())
    U = R / nr[:, None]
    Gm = U.T @ W / K  # dF/dM
    g = np.empty(9)
    for i in range(3):
        g[i] = np.sum(Gm * (_E[i] @ ShRot))
    SD = S
    for i in range(3):
        g[3 + i] = np.sum(Gm * (SD @ _DSH[i] @ Rot))
    SSh = S @ Sh
    g[6] = np.sum(Gm * (SSh @ Rz @ Ry @ _drot(Rx, 0)))
    g[7] = np.sum(Gm * (SSh @ Rz @ _drot(Ry, 1) @ Rx))
    g[8] = np.sum(Gm * (SSh @ _drot(Rz, 2) @ Ry @ Rx))
    return f, g


def _euler_zyx(R: np.ndarray) -> np.ndarray:
    """(phi, theta, psi) with R = Rz(psi) Ry(theta) Rx(phi)."""
    theta = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    psi = math.atan2(R[1, 0], R[0, 0])
    phi = math.atan2(R[2, 1], R[2, 2])
    return np.array([phi, theta, psi])


def _kabsch(W: np.ndarray, G: np.ndarray) -> np.ndarray:
    H = W.T @ G
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def minimize_box(
    A0: np.ndarray,
    W: np.ndarray,
    G: np.ndarray,
    *,
    maxiter: int = 200,
    gtol: float = 1e-10,
    ftol: float = 1e-10,
) -> tuple[np.ndarray, float, int]:
    """Minimise F_TA within Table I's box: BFGS on z with A = c + r sin(z) (c, r the box centre
    and half-width), so every iterate respects the ranges; A0 is moved 2 % inside the box (at a
    bound dA/dz = 0 would hold a parameter there). The numpy twin of
    `mapping._kernels_steps.ta_minimize` (same steps, same result)."""
    n = A0.shape[0]
    c = 0.5 * (_LO + _HI)
    r = 0.5 * (_HI - _LO)
    a = np.minimum(np.maximum(A0, _LO + 0.02 * (_HI - _LO)), _HI - 0.02 * (_HI - _LO))
    z = np.arcsin(np.clip((a - c) / r, -1.0, 1.0))
    f, gx = _objective(c + r * np.sin(z), W, G)
    g = gx * r * np.cos(z)
    nfev = 1
    H = np.eye(n)
    first = True
    for _ in range(maxiter):
        d = -(H @ g)
        dg = float(d @ g)
        if dg >= 0.0:
            H = np.eye(n)
            first = True
            d = -g
            dg = float(d @ g)
        t = 1.0
        if first:
            dn = float(np.max(np.abs(d)))
            if dn > 0.1:
                t = 0.1 / dn
        accepted = False
        for _ls in range(40):
            zn = z + t * d
            fn, gxn = _objective(c + r * np.sin(zn), W, G)
            nfev += 1
            if fn <= f + 1e-4 * t * dg:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        gn = gxn * r * np.cos(zn)
        s = zn - z
        y = gn - g
        sy = float(s @ y)
        if sy > 1e-16:
            if first:
                H = np.eye(n) * (sy / float(y @ y))
                first = False
            Hy = H @ y
            yHy = float(y @ Hy)
            H = (
                H
                + (sy + yHy) * np.outer(s, s) / (sy * sy)
                - (np.outer(Hy, s) + np.outer(s, Hy)) / sy
            )
        f_old = f
        z, f, g = zn, fn, gn
        if f_old - f <= ftol or float(np.max(np.abs(g))) < gtol:
            break
    return c + r * np.sin(z), float(f), nfev


def fit_twisted_affine(
    P: np.ndarray,
    G: np.ndarray,
    *,
    twist_mode: str,
    rho_sig: float,
    reflections: bool,
    maxiter: int = 200,
    optimizer: str = "auto",
) -> tuple[TwistedAffine, float, dict]:
    """Algorithm 2: the best twisted affine prefix over the discrete candidates."""
    p_bar = P.mean(axis=0)
    g_bar = G.mean(axis=0)
    X = P - p_bar
    Gc = G - g_bar
    refl = list(itertools.product((1.0, -1.0), repeat=3)) if reflections else [(1.0, 1.0, 1.0)]
    twists = [(0.0, 0.0), (np.pi, 0.0), (0.0, np.pi), (np.pi, np.pi)]
    best = (math.inf, None)
    n_eval = 0
    use_kernel = _kernels.enabled() if optimizer == "auto" else optimizer == "bfgs"
    for phi0, theta0 in twists:
        Wt = apply_twist(X, twist_mode, phi0, theta0, rho_sig)
        for r in refl:
            W = Wt * np.array(r)
            R0 = _kabsch(W, Gc)
            starts = [
                np.concatenate([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0], _euler_zyx(R0)]),
                np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            ]
            for A0 in starts:
                A0 = np.clip(A0, _LO, _HI)
                if use_kernel:
                    x, f, nfev = _kernels.steps().ta_minimize(
                        A0, _LO, _HI, W, Gc, _EPS2, maxiter, 1e-10, 1e-10
                    )
                else:
                    x, f, nfev = minimize_box(A0, W, Gc, maxiter=maxiter)
                n_eval += int(nfev)
                f = float(f)
                if f < best[0]:
                    best = (f, (np.array(x), r, phi0, theta0))
    f, (A, r, phi0, theta0) = best
    M = matrix(A) @ np.diag(r)
    table1 = {
        "a": A[:3].tolist(),
        "s": A[3:6].tolist(),
        "phi": float(A[6]),
        "theta": float(A[7]),
        "psi": float(A[8]),
        "r": list(r),
        "phi_t0": phi0,
        "theta_t0": theta0,
        "t": (g_bar - p_bar).tolist(),
    }
    prefix = TwistedAffine(M, p_bar, g_bar, twist_mode, phi0, theta0, rho_sig, params=table1)
    return prefix, f, {"objective_evaluations": n_eval, "candidates": len(refl) * len(twists)}


def fit_tadiff(
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None,
    dst_wxyz: np.ndarray | None,
    *,
    tol_m: float = 0.005,
    max_iterations: int = 100,
    mu: float = DEFAULT_MU,
    tol_rad: float = 0.01,
    backtrack: bool = True,
    stop_on: str = "max",
    twist: str = "true",
    rho_sig: float = DEFAULT_RHO_SIG,
    reflections: bool = True,
) -> StepMap:
    """Fit TA-DIFF. Options as `fit_diff`, plus `twist` (`"true"`: rotation about x by
    phi_t(x), then about y by theta_t(y), det 1; `"paper"`: the appendix's matrix, which
    folds), `rho_sig` [1/m] the twist sharpness, `reflections` whether the candidates include
    reflections (a reflected map is orientation-reversing)."""
    t0 = time.perf_counter()
    tol_m, max_iterations, mu, tol_rad, backtrack, stop_on = check_common_options(
        tol_m, max_iterations, mu, tol_rad, backtrack, stop_on
    )
    twist_mode = validate.choice("twist", twist, TWISTS)
    rho_sig = validate.positive("rho_sig", rho_sig)
    reflections = validate.flag("reflections", reflections)
    prefix, f_ta, info = fit_twisted_affine(
        src, dst, twist_mode=twist_mode, rho_sig=rho_sig, reflections=reflections
    )
    P1 = prefix.position(src)
    res = compose(
        P1,
        dst,
        src_wxyz,
        dst_wxyz,
        tol_m=tol_m,
        max_iterations=max_iterations,
        mu=mu,
        rotation=False,
        tol_rad=tol_rad,
        backtrack=backtrack,
        stop_on=stop_on,
    )
    m = StepMap(
        method="tadiff",
        src=src,
        dst=dst,
        report=None,
        steps=res.steps,
        prefix=prefix,
        has_orientation=src_wxyz is not None,
    )
    m.report = step_map_report(
        m,
        "tadiff",
        res,
        dst,
        src_wxyz,
        dst_wxyz,
        tol_m,
        tol_rad,
        t0,
        {
            "mu": mu,
            "stop_on": stop_on,
            "twist": twist_mode,
            "rho_sig": rho_sig,
            "reflections": reflections,
            "twisted_affine_error_m": f_ta,
            "twisted_affine": prefix.params,
            "orientation_reversing": bool(np.linalg.det(prefix.M) < 0),
            **info,
        },
    )
    return m
