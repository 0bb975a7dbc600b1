"""The certified map's candidate search: frames, steps, certification, ranking, limits."""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping import _kernels, quat
from mapping.base import FitReport
from mapping.cdiff.certificate import make_certificate
from mapping.cdiff.map import CertifiedMap
from mapping.cdiff.reference import swirl_numpy
from mapping.cdiff.swirls import SWIRL_COLUMNS, _apply_swirls, as_swirls

#: branch-and-bound effort per step (boxes) before it settles for a looser, still valid bound
_MAX_BOXES = 30_000


#: grid per axis of the fit-time gradient estimate over the keypoints' padded bounding box
_ESTIMATE_GRID = 6


#: a step scaled below this share of the residual counts as a stall (candidate abandoned)
_MIN_STEP = 0.02


#: a certified bound this many times the largest value seen also abandons the candidate
_MAX_LOOSENESS = 3.0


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
