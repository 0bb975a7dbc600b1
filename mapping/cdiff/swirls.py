"""The swirls of the certified map: geometry, gradient bound, choice (`_uncrossing_swirls`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping import _kernels, quat
from mapping.cdiff.reference import _cross, swirl_numpy

#: two keypoints whose straight paths come closer than this share of their distance "cross"
_CROSSING = 0.3


#: swirl widths tried, in units of the swirl's radius
_SWIRL_WIDTHS = (0.75, 1.0, 1.5, 2.5)


#: c_z / c_rho tried: 1 is a ball; larger values confine the swirl to a slab about the plane
#: of the pair (fewer other keypoints carried along)
_SWIRL_SLABS = (1.0, 4.0, 16.0)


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
