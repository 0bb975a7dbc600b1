"""Algorithm 1 (DIFF / R-DIFF): greedy composition of RBF steps, shared by TA-DIFF's residual.

Each iteration j:
  1. orientation (if fitted and not yet within `tol_rad`): keypoint n with the largest angle
     error, `c2 = p_n`, `v2 = q_n,goal (x) conj(q_n)`, rho2 by a vectorised grid search of
     F_Psi (eq. (F_orientation)); the step is kept only if it lowers F_Psi.
  2. position (if F_position >= `tol_m`): keypoint m with the largest error, `c1 = p_m`,
     `v1 = p_m,goal - p_m`, rho1 searched inside `(0, mu e^(1/2) / (sqrt(2) |v1|)]`; for R-DIFF
     also the orbital rotation about the centre (`c3`, `v3`, rho3 inside its own bound) and the
     better of the two is kept (Algorithm 1, lines 11-15).
     If no candidate lowers F_position (possible: the bounded RBF drags the other keypoints),
     `backtrack` halves v1 (which doubles the admissible rho) until a step lowers it; without
     `backtrack` the F-minimising admissible step is applied anyway (Algorithm 1 read
     literally), so the error may grow.
The loop ends when both errors are within tolerance or after `max_iterations` steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping import quat
from mapping._lbfgsb import forward_step, lbfgsb_scalar, one_blas_thread
from mapping.steps import ROTATION, TRANSLATION, Steps

SQRT_E_OVER_SQRT2 = math.exp(0.5) / math.sqrt(2.0)
#: relative rho grid (fractions of the bound) of the first search pass
_GRID = np.geomspace(1e-3, 1.0, 40)
#: refinement: fractions between the neighbours of the best grid point
_REFINE = np.linspace(0.0, 1.0, 17)[1:-1]
#: halvings of v1 tried when no full step lowers the error
_BACKTRACK = 12


@dataclass
class ComposeResult:
    steps: Steps
    P: np.ndarray
    Q: np.ndarray | None
    history_m: list[float] = field(default_factory=list)
    history_rad: list[float] = field(default_factory=list)
    converged: bool = False
    message: str = ""
    n_rotation: int = 0
    n_backtracked: int = 0


def _errors(P: np.ndarray, G: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", G - P, G - P))


def _search(cost, hi: float, lo_frac: float = 1e-3) -> tuple[float, float]:
    """Minimise cost(rho array) over (0, hi]: log grid, then one linear refinement."""
    grid = hi * _GRID if lo_frac == 1e-3 else np.geomspace(lo_frac * hi, hi, _GRID.size)
    f = cost(grid)
    i = int(np.argmin(f))
    lo_i, hi_i = max(i - 1, 0), min(i + 1, grid.size - 1)
    fine = grid[lo_i] + (grid[hi_i] - grid[lo_i]) * _REFINE
    ff = cost(fine)
    j = int(np.argmin(ff))
    if ff[j] < f[i]:
        return float(fine[j]), float(ff[j])
    return float(grid[i]), float(f[i])


def _search_lbfgsb(cost, hi: float) -> tuple[float, float]:
    """Minimise cost over [0, hi] as Gao et al.'s code does: scipy's L-BFGS-B from hi / 10
    with forward-difference derivatives (a local minimum near the start, not the grid's)."""

    def fg(x: float) -> tuple[float, float]:
        f = float(cost(np.array([x]))[0])
        h = forward_step(x, 0.0, hi)
        return f, (float(cost(np.array([x + h]))[0]) - f) / ((x + h) - x)

    with one_blas_thread():
        rho = lbfgsb_scalar(fg, hi / 10, 0.0, hi)
    return rho, float(cost(np.array([rho]))[0])


def _translation_cost(P, G, c, v):
    d2 = np.einsum("ij,ij->i", P - c, P - c)
    E = G - P

    def cost(rho: np.ndarray) -> np.ndarray:
        k = np.exp(-np.square(rho)[:, None] * d2[None, :])  # (R, K)
        r = E[None, :, :] - k[:, :, None] * v[None, None, :]
        return np.sqrt(np.einsum("rkj,rkj->rk", r, r)).mean(axis=1)

    return cost


def _rotation_cost(P, G, c, o, w, theta):
    d2 = np.einsum("ij,ij->i", P - c, P - c)
    U = P - o
    WU = np.cross(w, U)
    UW = (U @ w)[:, None] * w[None, :]
    E = G - o

    def cost(rho: np.ndarray) -> np.ndarray:
        a = np.exp(-np.square(rho)[:, None] * d2[None, :]) * theta  # (R, K)
        ca = np.cos(a)[:, :, None]
        sa = np.sin(a)[:, :, None]
        RU = U[None] * ca + WU[None] * sa + UW[None] * (1.0 - ca)
        r = E[None] - RU
        return np.sqrt(np.einsum("rkj,rkj->rk", r, r)).mean(axis=1)

    return cost


def _orientation_cost(P, Qc, Qg, c, w, theta):
    d2 = np.einsum("ij,ij->i", P - c, P - c)

    def cost(rho: np.ndarray) -> np.ndarray:
        half = 0.5 * theta * np.exp(-np.square(rho)[:, None] * d2[None, :])  # (R, K)
        a = np.concatenate([np.cos(half)[..., None], np.sin(half)[..., None] * w], axis=-1)
        q = quat.mul(a, Qc[None])
        dots = np.abs(np.einsum("rkj,kj->rk", q, Qg))
        return (2.0 * np.arccos(np.clip(dots, 0.0, 1.0))).mean(axis=1)

    return cost


def compose(
    P0: np.ndarray,
    G: np.ndarray,
    Q0: np.ndarray | None,
    QG: np.ndarray | None,
    *,
    tol_m: float,
    max_iterations: int,
    mu: float,
    rotation: bool,
    center: str = "centroid",
    tol_rad: float = 0.01,
    backtrack: bool = True,
    stop_on: str = "max",
    beta: float = 1.0,
    rho_search: str = "grid",
) -> ComposeResult:
    """Run Algorithm 1 from start positions P0 (K, 3) to goals G (K, 3).

    `stop_on` picks the position stopping test: `"mean"` (eq. F_position below tol_m, the
    paper's) or `"max"` (every keypoint within tol_m). Steps minimise F_position either way.
    Each position step moves by `beta` times its vector (its rho bound from the full vector);
    `rho_search` is `"grid"` (`_search`) or `"lbfgsb"` (`_search_lbfgsb`).
    """

    def stop_value(err: np.ndarray) -> float:
        return float(err.max()) if stop_on == "max" else float(err.mean())

    K = P0.shape[0]
    P = P0.copy()
    Q = None if Q0 is None else Q0.copy()
    kinds: list[int] = []
    centres: list[np.ndarray] = []
    rhos: list[float] = []
    vecs: list[np.ndarray] = []
    origins: list[np.ndarray] = []
    oc: list[np.ndarray] = []
    orho: list[float] = []
    orv: list[np.ndarray] = []
    res = ComposeResult(steps=Steps.empty(), P=P, Q=Q)
    err = _errors(P, G)
    F = float(err.mean())
    res.history_m.append(F)
    pos_stalled = False
    ori_stalled = Q is None
    if Q is not None:
        oerr = quat.angle_between(Q, QG)
        FO = float(oerr.mean())
        res.history_rad.append(FO)
    else:
        FO = 0.0
    # length scale of the keypoints for the orientation rho range
    if K > 1:
        D = np.linalg.norm(P0[:, None] - P0[None], axis=-1)
        D[np.diag_indices(K)] = np.inf
        d_min = float(D.min())
        span = float(np.max(np.where(np.isinf(D), 0, D)))
    else:
        d_min, span = 0.1, 0.1

    for _ in range(max_iterations):
        pos_todo = tol_m <= stop_value(err) and not pos_stalled
        ori_todo = Q is not None and tol_rad <= FO and not ori_stalled
        if not pos_todo and not ori_todo:
            break
        if ori_todo:
            n = int(np.argmax(oerr))
            rv = quat.to_rotvec(quat.mul(QG[n], quat.conj(Q[n])))
            th = float(np.linalg.norm(rv))
            if th > 0:
                w = rv / th
                cost = _orientation_cost(P, Q, QG, P[n], w, th)
                rho_b, fo = _search(
                    cost, 3.0 / d_min, lo_frac=min(1e-3, 0.01 / (span * 3.0 / d_min))
                )
                if fo < FO:
                    d = P - P[n]
                    half = 0.5 * th * np.exp(-(rho_b**2) * np.einsum("ij,ij->i", d, d))
                    a = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * w], axis=1)
                    Q = quat.mul(a, Q)
                    oc.append(P[n].copy())
                    orho.append(rho_b)
                    orv.append(rv)
                    oerr = quat.angle_between(Q, QG)
                    FO = float(oerr.mean())
                    res.history_rad.append(FO)
                else:
                    ori_stalled = True
            else:
                ori_stalled = True
        if pos_todo:
            search = _search if rho_search == "grid" else _search_lbfgsb
            step = _position_step(P, G, F, err, mu, rotation, center, backtrack, beta, search)
            if step is None:
                pos_stalled = True
            else:
                kind, c, rho, vec, origin, P_new, bt = step
                if kind == ROTATION:
                    res.n_rotation += 1
                res.n_backtracked += bt
                kinds.append(kind)
                centres.append(c)
                rhos.append(rho)
                vecs.append(vec)
                origins.append(origin)
                P = P_new
                err = _errors(P, G)
                F = float(err.mean())
                res.history_m.append(F)
        # Invariant: orientation step j was fitted at the positions entering position step j
        # (both lists grow together while both are active; once one stops it never restarts,
        # and orientation steps past the last position step see the final positions).

    res.converged = tol_m > stop_value(err) and (Q is None or tol_rad > FO)
    if not res.converged:
        parts = []
        if tol_m <= stop_value(err):
            parts.append(
                f"position error ({stop_on}) {stop_value(err) * 1e3:.3g} mm >= tol_m"
                + (" (no step lowers it)" if pos_stalled else f" after {len(kinds)} steps")
            )
        if Q is not None and tol_rad <= FO:
            parts.append(f"orientation error {FO:.3g} rad >= tol_rad")
        res.message = "; ".join(parts)
    z3 = np.zeros((0, 3))
    res.steps = Steps(
        np.array(kinds, dtype=np.int64),
        np.array(centres) if centres else z3,
        np.array(rhos),
        np.array(vecs) if vecs else z3,
        np.array(origins) if origins else z3,
        np.array(oc) if oc else z3,
        np.array(orho),
        np.array(orv) if orv else z3,
    )
    res.P = P
    res.Q = Q
    return res


def _position_step(P, G, F, err, mu, rotation, center, backtrack, beta=1.0, search=_search):
    """The best admissible step that lowers F, or None."""
    m = int(np.argmax(err))
    c = P[m].copy()
    v = G[m] - P[m]
    nv = float(np.linalg.norm(v))
    if nv == 0.0:
        return None
    best = None
    hi = mu * SQRT_E_OVER_SQRT2 / nv
    rho_t, f_t = search(_translation_cost(P, G, c, beta * v), hi)
    best = (f_t, TRANSLATION, c, rho_t, beta * v, np.zeros(3))
    if rotation:
        rot = _rotation_candidate(P, G, mu, center, beta, search)
        if rot is not None and rot[0] < best[0]:
            best = rot
    bt = 0
    if f_t >= F and backtrack:
        # the full translation does not lower F: halve v (doubling the admissible rho) while
        # that keeps improving, and compare with the rotation (R-DIFF) as Algorithm 1 does
        scale = 1.0
        shrunk = None
        for i in range(_BACKTRACK):
            scale *= 0.5
            vs = v * scale
            rho_s, f_s = search(_translation_cost(P, G, c, beta * vs), hi / scale)
            if shrunk is not None and f_s >= shrunk[0]:
                break
            if f_s < F and (shrunk is None or f_s < shrunk[0]):
                shrunk = (f_s, TRANSLATION, c, rho_s, beta * vs, np.zeros(3))
                bt = i + 1
        if shrunk is not None and shrunk[0] < best[0]:
            best = shrunk
        else:
            bt = 0
        if best[0] >= F:
            return None
    _, kind, c, rho, vec, origin = best
    P_new = _apply(P, kind, c, rho, vec, origin)
    return kind, c, rho, vec, origin, P_new, bt


def _rotation_candidate(P, G, mu, center, beta=1.0, search=_search):
    o = P.mean(axis=0) if center == "centroid" else np.zeros(3)
    U = P - o
    E = G - o
    rvs = quat.rotations_between(U, E)
    ang = np.linalg.norm(rvs, axis=1)
    i = int(np.argmax(ang))
    th = float(ang[i])
    if th < 1e-9:
        return None
    w = rvs[i] / th
    c = P[i].copy()
    arc = th * float(np.linalg.norm(np.cross(w, c - o)))
    if arc < 1e-12:
        return None
    hi = mu * SQRT_E_OVER_SQRT2 / arc
    rho, f = search(_rotation_cost(P, G, c, o, w, beta * th), hi)
    return (f, ROTATION, c, rho, beta * rvs[i], o.copy())


def _apply(P, kind, c, rho, vec, origin):
    d = P - c
    k = np.exp(-(rho**2) * np.einsum("ij,ij->i", d, d))
    if kind == TRANSLATION:
        return P + k[:, None] * vec
    th = float(np.linalg.norm(vec))
    w = vec / th
    U = P - origin
    a = k * th
    ca = np.cos(a)[:, None]
    sa = np.sin(a)[:, None]
    return origin + U * ca + np.cross(w, U) * sa + (U @ w)[:, None] * w[None, :] * (1.0 - ca)
