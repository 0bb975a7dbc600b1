"""cdiff's compiled fitting kernels against their numpy references, and the candidate ranking's
shortcuts (abandoned estimates, frame screening) against exhaustive ranking."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mapping
from mapping import _kernels, quat
from mapping.cdiff import fit as cfit
from mapping.cdiff import reference as cref
from mapping.cdiff import search as csearch
from mapping.cdiff import swirls as csw

MU, TOL, ITERS, REL = 0.9, 1e-5, 100, 0.25


def _swap_problem(seed: int, K: int) -> tuple[np.ndarray, np.ndarray]:
    """A kswap-like layout: a rigid motion plus 1 cm noise, two keypoints swapped."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.1, 0.6, (K, 3))
    R = quat.rotvec_matrix(rng.normal(0.0, 0.3, 3))
    dst = (src - 0.35) @ R.T + 0.35 + rng.uniform(-0.05, 0.05, 3)
    dst += rng.normal(0.0, 0.006, (K, 3))
    a, b = rng.choice(K, size=2, replace=False)
    dst[[a, b]] = dst[[b, a]]
    return src, dst


def _frames(P: np.ndarray, G: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Affine parts with and without their uncrossing swirls (as `fit_cdiff` builds them)."""
    out = []
    for M, b in (csearch._similarity(P, G, scale=True), csearch._trimmed_rigid(P, G)):
        out.append((M, b, np.zeros((0, csw.SWIRL_COLUMNS))))
        Sw = csw._uncrossing_swirls(P @ M.T + b, G)
        if Sw.shape[0]:
            out.append((M, b, Sw))
    return out


def _sampled(Q, W, sigma):
    v = _kernels.cdiff().lipschitz_sample(Q, W, sigma)
    return v, v


def _certified(Q, W, sigma):
    upper, seen, _ = _kernels.cdiff().lipschitz_bound(Q, W, sigma, REL, MU, csearch._MAX_BOXES)
    crude = float(np.sqrt((W**2).sum(1)).sum()) * math.exp(-0.5) / sigma * (1 + 1e-12)
    return min(upper, crude), seen


def _numpy_steps(P, G, Mb, w, bound):
    return csearch._fit_steps(
        P,
        G,
        *Mb,
        width=w,
        mu=MU,
        tol_m=TOL,
        max_iterations=ITERS,
        bound=bound,
        chol=_kernels.cdiff().chol_solve,
    )


def _numpy_rank_fit(P, G, Mb, w, X):
    """The numpy ranking fit: (converged, gradient estimate)."""
    st = _numpy_steps(P, G, Mb, w, _sampled)
    blank = mapping.FitReport("cdiff", 0.0, 0.0, (), 0, False, 0.0)
    m = csearch._build(P, G, st, REL, blank, None)
    return st.converged, csearch._gradient_estimate(m, X)


@pytest.mark.parametrize("seed, K", [(0, 5), (1, 6), (2, 8), (3, 10), (4, 4)])
def test_fit_sampled_equals_the_numpy_ranking_fit(seed: int, K: int) -> None:
    P, G = _swap_problem(seed, K)
    X = csearch._estimate_points(P)
    kern = _kernels.cdiff()
    bufs = csearch._rank_buffers(K, ITERS)
    n = 0
    for Mb in _frames(P, G):
        for w in cfit._AUTO_WIDTHS:
            ref = _numpy_rank_fit(P, G, Mb, w, X)
            Q0 = csearch._frame_points(P, *Mb)
            fast = csearch._rank_fast(kern, Q0, G, Mb, w, MU, TOL, ITERS, X, bufs)
            if fast is None:  # a nearly singular kernel matrix: the numpy path is used
                continue
            n += 1
            assert fast[0] == ref[0]
            assert fast[1] == pytest.approx(ref[1], rel=1e-12, abs=1e-12)
            # an estimate abandoned above `stop` returns a value above it, never a wrong
            # "below"; one that stays below is exact
            for stop in (0.5 * ref[1], 0.999 * ref[1], 1.001 * ref[1]):
                _, g = csearch._rank_fast(kern, Q0, G, Mb, w, MU, TOL, ITERS, X, bufs, stop)
                if not ref[0]:
                    assert g == math.inf
                elif ref[1] > stop:
                    assert stop < g <= ref[1] * (1 + 1e-12)
                else:
                    assert g == pytest.approx(ref[1], rel=1e-12)
    assert n >= 4


@pytest.mark.parametrize("seed, K", [(0, 5), (2, 8), (4, 4), (5, 12)])
def test_fit_certified_equals_the_numpy_certified_fit(seed: int, K: int) -> None:
    P, G = _swap_problem(seed, K)
    kern = _kernels.cdiff()
    for Mb in _frames(P, G)[:3]:
        for w in (1.0, 0.5):
            ref = _numpy_steps(P, G, Mb, w, _certified)
            fast = csearch._certified_fast(
                kern, P, G, Mb, w, mu=MU, tol_m=TOL, max_iterations=ITERS, rel_tol=REL
            )
            assert fast is not None
            assert fast.converged == ref.converged
            assert len(fast.sigma) == len(ref.sigma)
            np.testing.assert_allclose(fast.sigma, ref.sigma, rtol=1e-12)
            np.testing.assert_allclose(fast.L, ref.L, rtol=1e-12)
            np.testing.assert_allclose(fast.seen, ref.seen, rtol=1e-12)
            for a, b in zip(fast.C + fast.W, ref.C + ref.W, strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
            assert all(0 <= L < 1 for L in fast.L)


@pytest.mark.parametrize("seed", range(5))
def test_ring_kernels_equal_the_numpy_ring_search(seed: int) -> None:
    rng = np.random.default_rng(seed)
    K = int(rng.integers(5, 12))
    Q, G = _swap_problem(seed, K)
    i, j = 0, 1 + seed % (K - 1)
    rc = csw._ring_candidates(Q, G, i, j)
    assert rc is not None
    ref = csw._ring_scores_numpy(Q, G, rc)
    kern = _kernels.cdiff()
    o, uh, r0, w, ang = csw._swirl_axes(Q, G, i, j)
    prm = np.empty((ref.size, 5))
    kern.ring_candidates(o, uh, r0, w, ang, csw._RING_WIDTHS_A, csw._RING_LIFTS_A, prm)
    for c, name in enumerate(("th0", "c_rho", "r02", "c_z", "c_q")):
        np.testing.assert_allclose(prm[:, c], rc[name].reshape(-1), rtol=1e-12)
    score = np.empty(ref.size)
    kern.ring_scores(Q, G, o, w, *prm.T.copy(), r0, score)
    np.testing.assert_allclose(score, ref.reshape(-1), rtol=1e-12)
    # the compiled and the numpy `_ring_swirl` pick the same swirl
    fast = csw._ring_swirl(Q, G, i, j)
    _kernels.set_enabled(False)
    try:
        slow = csw._ring_swirl(Q, G, i, j)
    finally:
        _kernels.set_enabled(True)
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("seed", range(6))
def test_crossing_pair_and_swirl_application_equal_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    K = int(rng.integers(2, 14))
    Q, G = _swap_problem(seed, K) if K >= 2 else (None, None)
    i, j, sev = _kernels.cdiff().crossing_pair(Q, G)
    ref = csw._crossing_severity(Q, G)
    assert (i, j) == csw._crossing_pair_numpy(Q, G)
    assert sev == pytest.approx(ref[i, j], rel=1e-12)
    py = _kernels.python(_kernels.cdiff()).crossing_pair(Q, G)
    assert py[:2] == (i, j) and py[2] == pytest.approx(sev, rel=1e-12)
    Sw = csw._uncrossing_swirls(Q, G)
    ref_Y = Q
    for sw in Sw:
        ref_Y = cref.swirl_numpy(ref_Y, None, sw)[0]
    np.testing.assert_allclose(csw._apply_swirls(Q, Sw), ref_Y, rtol=0, atol=1e-12)


def _exhaustive_keys(P, G, cands, X):
    keys = {}
    for i, (_, Mb, w) in enumerate(cands):
        conv, g = _numpy_rank_fit(P, G, Mb, w, X)
        keys[i] = (not conv, g, i)
    return keys


@pytest.mark.parametrize("seed, K", [(0, 4), (1, 6), (2, 8), (6, 7)])
def test_ranking_shortcuts_keep_the_first_places(seed: int, K: int) -> None:
    """Abandoned estimates never change the first `keep` places; with K >= 5 the frames are
    screened with the first width, and the first places are those of the screened set."""
    P, G = _swap_problem(seed, K)
    X = csearch._estimate_points(P)
    frames = _frames(P, G)
    widths = cfit._AUTO_WIDTHS
    cands = [("f", Mb, w) for Mb in frames for w in widths]
    keys = _exhaustive_keys(P, G, cands, X)
    if K >= csearch._SCREEN_MIN_K and len(frames) > csearch._SCREEN_FRAMES:
        firsts = sorted(keys[f * len(widths)] for f in range(len(frames)))
        top = {k[2] // len(widths) for k in firsts[: csearch._SCREEN_FRAMES]}
        pool = [k for i, k in keys.items() if i % len(widths) == 0 or i // len(widths) in top]
    else:
        pool = list(keys.values())
    expected = [k[2] for k in sorted(pool)]

    def attempt_sampled(Mb, w):
        st = _numpy_steps(P, G, Mb, w, _sampled)
        m = csearch._build(
            P, G, st, REL, mapping.FitReport("cdiff", 0.0, 0.0, (), 0, False, 0.0), None
        )
        return m, st, csearch._gradient_estimate(m, X)

    for keep in (1, 3):
        order = csearch._rank(
            cands,
            len(widths),
            P,
            G,
            attempt_sampled,
            _kernels.cdiff(),
            mu=MU,
            tol_m=TOL,
            max_iterations=ITERS,
            X=X,
            keep=keep,
        )
        assert order[:keep] == expected[:keep]


def test_lipschitz_bound_binary_split_stays_an_upper_bound() -> None:
    """The branch and bound (boxes split in two across their longest side) bounds every
    sampled value and is tight to its relative tolerance."""
    rng = np.random.default_rng(9)
    for _ in range(5):
        K = int(rng.integers(3, 10))
        C = rng.uniform(0.0, 0.4, (K, 3))
        W = rng.normal(0.0, 0.03, (K, 3))
        sigma = float(rng.uniform(0.05, 0.15))
        upper, seen, boxes = _kernels.cdiff().lipschitz_bound(C, W, sigma, 0.1, 0.0, 200_000)
        Xs = C.min(0) - 2 * sigma + rng.uniform(0, 1, (20000, 3)) * (np.ptp(C, 0) + 4 * sigma)
        E = Xs[:, None, :] - C[None]
        k = np.exp(-0.5 / sigma**2 * (E**2).sum(-1))
        D = np.einsum("ka,nkb->nab", W, -(1 / sigma**2) * k[..., None] * E)
        sampled = np.linalg.norm(D, 2, axis=(1, 2)).max()
        assert sampled <= upper
        assert seen <= upper <= seen * 1.1 * (1 + 1e-9)
        assert boxes < 200_000


def test_kswap_like_fit_is_exact_certified_and_fast_path_consistent() -> None:
    P, G = _swap_problem(3, 8)
    m = mapping.fit("cdiff", P, G)
    assert m.report.error_max_m <= 1e-9
    assert m.certificate.valid
    assert m.report.details["certified_fits"] == 1
    X = csearch._estimate_points(P)
    J = m.jacobian(X)
    assert np.linalg.det(J).min() > 0
