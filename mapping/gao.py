"""DIFF as Gao et al.'s public code computes it (`fit("diff", ..., variant="gao")`).

Their `iteration.mapping` (GitHub happygaoxiao/Diffeormorphism, `iteration_mapping.py`) differs
from Algorithm 1 as replica runs it by default in four ways, all reproduced here:

- each position step moves the worst keypoint by `beta v` with `beta` fixed at 0.9 (their
  bounds on beta are (0.9, 0.9)), while the bound on rho still uses the full `|v|`:
  `rho in [0, mu sqrt(e / 2) / |v|]`;
- rho is found by scipy's L-BFGS-B (`minimize` from `bound / 10`, forward-difference
  gradients), cost = mean distance to the goals; the step is applied whether or not it lowers
  that cost;
- the loop always takes `max_iterations` steps (no tolerance);
- orientations get their own step after each position step: the keypoint with the largest
  angle under their `ori_dis` (`arccos(clip(2 (q1 . q2)^2 - 1, 1e-12, 1 - 1e-12))`, which
  saturates at pi/2), `v_q0 = q_goal / q` (their quaternion quotient, no hemisphere choice),
  `q -> (v_q0^beta)^k(p) q` with rho from SLSQP in [0, 20] starting at 0.5, centred at that
  keypoint's position after the position step.

One protection is kept from replica: where the worst keypoint error is exactly zero their bound
divides by zero and the whole map turns NaN; here the position steps stop there (a step with
`v = 0` is the identity, so this is the limit of their step), the orientation steps go on.

`positions_numpy` runs their search through scipy itself (the reference);
`mapping._kernels_gao.gao_positions` is the compiled equivalent used when the kernels are on.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
from scipy.optimize import minimize

from mapping import _kernels, quat
from mapping._lbfgsb import lbfgsb_scalar, one_blas_thread
from mapping._report import measured_report
from mapping.steps import TRANSLATION, StepMap, Steps

#: their fixed step scale (bounds (0.9, 0.9) on beta)
GAO_BETA = 0.9
#: their orientation rho range and start
O_RHO_MAX = 20.0
O_RHO_START = 0.5
_ORI_EPS = 1e-12
_QUAT_EPS = 1e-14


def position_cost(x: np.ndarray, P: np.ndarray, v0: np.ndarray, c: np.ndarray, G: np.ndarray):
    """Their `pos_cost_fun`: x = (rho, beta); mean distance to the goals after the step."""
    n = P.shape[0]
    x22 = P + x[1] * np.repeat(v0.reshape(1, -1), n, axis=0) * np.exp(
        -(x[0] ** 2) * np.sum((P - c.reshape(1, -1)) ** 2, axis=1).reshape(-1, 1)
    )
    return np.sum(np.sqrt(np.sum((x22 - G) ** 2, axis=1))) / n


def rho_scipy(P: np.ndarray, G: np.ndarray, c: np.ndarray, v0: np.ndarray, hi: float, beta: float):
    """Their rho search, through scipy exactly as they call it (beta fixed by its bounds)."""
    res = minimize(
        position_cost, np.array([hi / 10, 0.5]), (P, v0, c, G), bounds=((0, hi), (beta, beta))
    )
    return float(res.x[0]), float(res.x[1])


def positions_numpy(P0: np.ndarray, G: np.ndarray, max_iterations: int, mu: float, beta: float):
    """Their position loop through scipy `minimize` and numpy, as their code runs it:
    (centres (J, 3), rhos (J,), vecs (J, 3), positions (J + 1, K, 3) before each step and
    after the last)."""
    P = P0.copy()
    Ps = [P]
    cst = np.sqrt(np.exp(1.0) / 2)
    centres, rhos, vecs = [], [], []
    for _ in range(max_iterations):
        m = int(np.argmax(np.sum((P - G) ** 2, axis=1)))
        c = P[m].copy()
        v0 = G[m] - c
        nv = np.sqrt(np.sum(v0**2))
        if nv == 0.0:
            break  # their bound would divide by zero here
        hi = mu * cst / nv
        rho, b = rho_scipy(P, G, c, v0, hi, beta)
        v = b * v0
        P = P + np.exp(-(rho**2) * np.sum((P - c) ** 2, axis=1).reshape(-1, 1)) * v.reshape(1, -1)
        Ps.append(P)
        centres.append(c)
        rhos.append(rho)
        vecs.append(v)
    return _stacked(centres, rhos, vecs, Ps)


def positions_compiled(P0: np.ndarray, G: np.ndarray, max_iterations: int, mu: float, beta: float):
    """The same loop with the cost, its derivative and the step compiled, and scipy's
    L-BFGS-B routine driven directly (`lbfgsb_scalar`): ~0.1 ms a step instead of ~2 ms."""
    k = _kernels.gao()
    P = np.array(P0, dtype=float, order="C")
    centres, rhos, vecs, Ps = [], [], [], [P.copy()]
    with one_blas_thread():
        _compiled_loop(k, P, G, max_iterations, mu, beta, centres, rhos, vecs, Ps)
    return _stacked(centres, rhos, vecs, Ps)


def _compiled_loop(k, P, G, max_iterations, mu, beta, centres, rhos, vecs, Ps) -> None:
    cst = math.sqrt(math.exp(1.0) / 2)
    for _ in range(max_iterations):
        c, v0, nv = k.worst_keypoint(P, G)
        if nv == 0.0:
            break
        hi = mu * cst / nv
        vb = beta * v0

        def fg(x: float, c=c, vb=vb, hi=hi) -> tuple[float, float]:
            return k.cost_and_derivative(P, G, c, vb, x, 0.0, hi)

        rho = lbfgsb_scalar(fg, hi / 10, 0.0, hi)
        k.apply_step(P, c, vb, rho)
        Ps.append(P.copy())
        centres.append(c)
        rhos.append(rho)
        vecs.append(vb)


def _stacked(centres, rhos, vecs, Ps):
    z3 = np.zeros((0, 3))
    return (
        np.array(centres) if centres else z3,
        np.array(rhos, dtype=float),
        np.array(vecs) if vecs else z3,
        np.array(Ps),
    )


# -- orientation: their step, in rotation vectors ---------------------------------------------


def ori_dis(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Their angle function: in [~1.4e-6, pi/2] (the clip saturates it at a quarter turn)."""
    tmp = 2 * np.sum(q1 * q2, axis=-1) ** 2 - 1
    return np.arccos(np.clip(tmp, _ORI_EPS, 1 - _ORI_EPS))


def _log_vec(q: np.ndarray) -> np.ndarray:
    """Vector part of numpy-quaternion's `log(q)` (angle/2 in [0, pi] times the axis)."""
    b = float(np.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2))
    if b <= _QUAT_EPS * abs(q[0]):
        return np.array([np.pi, 0.0, 0.0]) if q[0] < 0 else np.zeros(3)
    return q[1:] * (np.arctan2(b, q[0]) / b)


def _quotient(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a / b = a (x) b^-1 for quaternions (wxyz)."""
    return quat.mul(a, quat.conj(b) / float(np.dot(b, b)))


def _turn(P: np.ndarray, Q: np.ndarray, c: np.ndarray, rho: float, rotvec: np.ndarray):
    """`q -> exp(k(p) rotvec / 2) (x) q` for every row (k the RBF at c)."""
    k = np.exp(-(rho**2) * np.sum((P - c) ** 2, axis=1))
    ang = float(np.linalg.norm(rotvec))
    if ang == 0.0:
        return Q
    half = 0.5 * k * ang
    a = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * (rotvec / ang)], axis=1)
    return quat.mul(a, Q)


def orientation_step(P: np.ndarray, Q: np.ndarray, QG: np.ndarray, beta: float):
    """One of their orientation steps at positions P: (centre, rho, rotation vector, new Q)."""
    n = int(np.argmax(ori_dis(Q, QG)))
    c = P[n].copy()
    lv = _log_vec(_quotient(QG[n], Q[n]))  # v_q0 = q_goal / q, its log (half the rotation)

    def cost(x: np.ndarray) -> float:
        return float(np.mean(ori_dis(_turn(P, Q, c, x[0], 2.0 * x[1] * lv), QG)))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = minimize(
            cost,
            np.array([O_RHO_START, 0.5]),
            method="SLSQP",
            bounds=[(0, O_RHO_MAX), (beta, beta)],
        )
    rho, b = float(res.x[0]), float(res.x[1])
    rotvec = 2.0 * b * lv
    return c, rho, rotvec, _turn(P, Q, c, rho, rotvec)


def fit_gao(
    method: str,
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None,
    dst_wxyz: np.ndarray | None,
    *,
    tol_m: float,
    max_iterations: int,
    mu: float,
    beta: float,
    tol_rad: float,
) -> StepMap:
    """Fit DIFF as their code does (see the module docstring); options already validated."""
    t0 = time.perf_counter()
    P0 = np.ascontiguousarray(src, dtype=float)
    G = np.ascontiguousarray(dst, dtype=float)
    positions = positions_compiled if _kernels.enabled() else positions_numpy
    centres, rhos, vecs, Ps = positions(P0, G, max_iterations, mu, beta)
    J = rhos.shape[0]
    z3 = np.zeros((0, 3))
    kind = np.full(J, TRANSLATION, dtype=np.int64)
    steps = Steps(kind, centres, rhos, vecs, np.zeros((J, 3)), z3, np.zeros(0), z3)
    # the mean error entering each step and at the end (the paper's stopping rule, reported
    # in details, not applied)
    history = [float(np.linalg.norm(P - G, axis=1).mean()) for P in Ps]
    if src_wxyz is not None:
        oc, orho, orv = _orientation_steps(Ps, src_wxyz, dst_wxyz, beta, max_iterations)
        steps = Steps(kind, centres, rhos, vecs, np.zeros((J, 3)), oc, orho, orv)
    m = StepMap(
        method=method,
        src=src,
        dst=dst,
        report=None,
        steps=steps,
        has_orientation=src_wxyz is not None,
    )
    below = [j for j, e in enumerate(history) if e < tol_m]
    message = ""
    if max_iterations > J:
        message = (
            f"stopped after {J} of {max_iterations} steps: every keypoint is exact (their "
            "bound would divide by zero at the next step)"
        )
    m.report = measured_report(
        m,
        method,
        dst,
        src_wxyz,
        dst_wxyz,
        iterations=J,
        converged=None,
        tol_m=tol_m,
        tol_rad=tol_rad,
        t0=t0,
        orientation_iterations=0 if src_wxyz is None else max_iterations,
        message=message,
        details={
            "variant": "gao",
            "mu": mu,
            "beta": beta,
            "rho_search": "lbfgsb",
            "stop_on": "steps",
            "steps_to_mean_tol": below[0] if below else None,
            "error_history_m": history,
        },
    )
    return m


def _orientation_steps(Ps: list[np.ndarray], Q0: np.ndarray, QG: np.ndarray, beta: float, n: int):
    """Their n orientation steps, step j at the positions after position step j (the last
    positions once those stop). A StepMap's orientation step j sees the positions entering
    position step j, so the list leads with an identity step."""
    Q = np.array(Q0, dtype=float)
    oc, orho, orv = [np.zeros(3)], [0.0], [np.zeros(3)]
    for j in range(n):
        c, rho, rv, Q = orientation_step(Ps[min(j + 1, len(Ps) - 1)], Q, QG, beta)
        oc.append(c)
        orho.append(rho)
        orv.append(rv)
    return np.array(oc), np.array(orho), np.array(orv)
