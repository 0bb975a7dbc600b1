"""cdiff's hyperbolic swirls: the profile, the swirl's exact gradient bound, Jacobian, inverse
and compiled twin; the swirl that undoes a swap; the swap-hypothesis rigid fit; and the fit
that uses them (on `replica bench mapping`'s kswap layouts)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import mapping
from mapping import _kernels, quat
from mapping.cdiff import reference as cref
from mapping.cdiff import search as csearch
from mapping.cdiff import swirls as csw
from server.bench.mapping_protocols_k import kswap
from tests.mapping.conftest import swirl_map


def _hyperbolic_params(rng: np.random.Generator, d0: float) -> np.ndarray:
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    sw = np.zeros(csw.SWIRL_COLUMNS)
    sw[:3] = rng.uniform(0.2, 0.4, 3)
    sw[3:6] = w
    sw[6] = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, math.pi)
    sw[8] = rng.uniform(0.02, 0.15) ** 2
    sw[11] = d0
    sw[12] = d0 + rng.uniform(0.3, 3.0)
    sw[13] = rng.uniform(0.02, 0.5)
    return sw


def _frame(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.cross(w, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 0.1:
        a = np.cross(w, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(w, a)


def _points_at(sw: np.ndarray, delta: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points at hyperbolic distances delta (N,) from the swirl's centre circle (r_c, 0),
    in random directions of the half-plane and at random azimuths."""
    o, w, rc = sw[:3], sw[3:6], math.sqrt(sw[8])
    a, b = _frame(w)
    # the hyperbolic circle of radius delta about (rc, 0): centre (rc cosh d, 0), radius
    # rc sinh d (Euclidean, in the half-plane)
    ang = rng.uniform(0.0, 2 * np.pi, delta.shape)
    rho = rc * np.cosh(delta) + rc * np.sinh(delta) * np.cos(ang)
    z = rc * np.sinh(delta) * np.sin(ang)
    phi = rng.uniform(0.0, 2 * np.pi, delta.shape)
    radial = np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b
    return o + rho[:, None] * radial + z[:, None] * w


@pytest.mark.parametrize("edge", [0.02, 0.05, 0.3, 0.5])
def test_ramp_is_c1_and_falls_from_one_to_zero(edge: float) -> None:
    t = np.linspace(-0.5, 1.5, 20001)
    h, dh = cref.ramp_numpy(t, edge)
    assert (h[t <= 0] == 1).all() and (h[t >= 1] == 0).all()
    assert (np.diff(h) <= 0).all()
    # h' is the derivative of h, and continuous (C^1), at most 1 / (1 - edge) steep
    mid = 0.5 * (t[1:] + t[:-1])
    _, dh_mid = cref.ramp_numpy(mid, edge)
    np.testing.assert_allclose(np.diff(h) / np.diff(t), dh_mid, atol=1e-6)
    assert np.abs(np.diff(dh)).max() < 1e-3 / edge
    assert -dh.min() == pytest.approx(1.0 / (1.0 - edge))
    # the compiled kernel's profile (its Python source) is the same function
    kernel = _kernels.cdiff()._ramp
    ramp = getattr(kernel, "py_func", kernel)
    for ti in np.linspace(-0.2, 1.2, 141):
        h1, dh1 = cref.ramp_numpy(np.array([ti]), edge)
        assert ramp(float(ti), edge) == pytest.approx((h1[0], dh1[0]), rel=1e-15, abs=1e-15)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("d0", [0.0, 0.4])
def test_hyperbolic_swirl_is_volume_preserving_with_an_exact_bound(seed: int, d0: float) -> None:
    rng = np.random.default_rng(seed)
    sw = _hyperbolic_params(rng, d0)
    d1 = sw[12]
    # the core, the ramp (densely), beyond it; the centre circle itself and points near the axis
    delta = np.concatenate([rng.uniform(0.0, d1 + 1.0, 3000), np.zeros(20)])
    X = _points_at(sw, delta, rng)
    near_axis = sw[:3] + rng.normal(0, 1e-3, (20, 1)) * sw[3:6] + 1e-9 * rng.normal(size=(20, 3))
    X = np.concatenate([X, near_axis])
    Y, J = cref.swirl_numpy(X, np.broadcast_to(np.eye(3), (X.shape[0], 3, 3)).copy(), sw)
    assert np.isfinite(J).all()
    np.testing.assert_allclose(np.linalg.det(J), 1.0, atol=1e-9)
    norms = np.linalg.norm(J, 2, axis=(1, 2))
    bound = csw.swirl_gradient_bound(sw)
    assert norms.max() <= bound
    assert norms.max() >= 0.999 * bound  # the bound is attained on the ramp: exact, not loose
    # rigid inside the core, untouched beyond the ramp
    E = X - sw[:3]
    z = E @ sw[3:6]
    rho = np.sqrt(np.maximum((E * E).sum(1) - z * z, 0.0))
    out = rho > 1e-6
    cosh = ((E * E).sum(1) + sw[8]) / (2 * math.sqrt(sw[8]) * np.where(out, rho, 1.0))
    out &= np.arccosh(np.maximum(cosh, 1.0)) >= d1
    np.testing.assert_allclose(Y[out], X[out], rtol=0, atol=1e-15)
    # the Jacobian is the derivative of the swirl (away from the ramp's kinks in h'')
    h = 1e-7
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (cref.swirl_numpy(X + e, None, sw)[0] - cref.swirl_numpy(X - e, None, sw)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, a], fd, atol=1e-4 * max(1.0, np.abs(J).max()))
    # the compiled kernel agrees with the numpy reference; the inverse turns back
    m = swirl_map(sw, X, Y)
    np.testing.assert_allclose(m.position(X), Y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jacobian(X), J, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.inverse_position(Y[:300]), X[:300], atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_hyperbolic_swirl_undoes_a_swap_and_leaves_the_rest(seed: int) -> None:
    rng = np.random.default_rng(seed)
    Q = kswap(seed, n=1, ks=(8,))[0].src
    G = Q.copy()
    i, j = rng.choice(8, size=2, replace=False)
    G[[i, j]] = G[[j, i]]
    out = csw._hyperbolic_swirl(Q, G, int(i), int(j))
    assert out is not None
    sw, score = out
    Y = cref.swirl_numpy(Q, None, sw)[0]
    np.testing.assert_allclose(Y, G, rtol=0, atol=1e-12)  # the pair swapped, the rest unmoved
    others = [k for k in range(8) if k not in (i, j)]
    np.testing.assert_allclose(Y[others], Q[others], rtol=0, atol=1e-15)
    # nothing remains for the steps, so the predicted gradient is the swirl's own bound
    assert score == pytest.approx(csw.swirl_gradient_bound(sw), rel=1e-9)
    assert sw[12] > sw[11] == pytest.approx(0.0, abs=1e-12)


def test_swap_rigid_finds_the_pair_and_the_motion() -> None:
    rng = np.random.default_rng(3)
    src = kswap(3, n=1, ks=(9,))[0].src
    R = quat.rotvec_matrix(np.array([0.2, -0.4, 0.3]))
    t = np.array([0.03, -0.02, 0.05])
    dst = src @ R.T + t
    dst[[2, 6]] = dst[[6, 2]]
    out = csearch._swap_rigid(src, dst)
    assert out is not None
    M, b, i, j = out
    assert {i, j} == {2, 6}
    np.testing.assert_allclose(M, R, atol=1e-12)
    np.testing.assert_allclose(b, t, atol=1e-12)
    # nothing swapped (a rigid motion plus 2-5 cm per keypoint): no swap hypothesis
    d = rng.normal(size=(9, 3))
    d *= rng.uniform(0.02, 0.05, (9, 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    assert csearch._swap_rigid(src, src @ R.T + t + d) is None
    assert csearch._swap_rigid(src[:4], dst[:4]) is None  # K < 5


def test_a_swap_is_fitted_with_a_hyperbolic_swirl_less_steeply_than_with_a_ring(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ratios = {}
    hyperbolic_fits = 0
    for family in ("hyperbolic", "ring"):
        monkeypatch.setattr(csw, "_FAMILY", family)
        rs = []
        for env in kswap(0, n=6, ks=(8,)):
            m = mapping.fit("cdiff", env.src, env.dst)
            assert m.report.error_max_m < 1e-5
            q = mapping.quality(m, lo=0.1, hi=0.6, spacing=0.025)
            assert q.min_det > 0 and not q.folds
            assert m.report.certificate.gradient_bound >= q.max_gradient
            if family == "hyperbolic":
                hyperbolic_fits += bool((m.Sw[:, 12] > 0).any())
            else:
                assert not (m.Sw[:, 12] > 0).any()
            rs.append(q.gradient_ratio)
        ratios[family] = float(np.median(rs))
    # the ranking may still prefer a frame without swirls; most swaps get a hyperbolic one
    assert hyperbolic_fits >= 4
    assert ratios["hyperbolic"] < 0.85 * ratios["ring"]
    assert ratios["hyperbolic"] < 2.2


def test_malformed_hyperbolic_swirls_are_refused() -> None:
    sw = _hyperbolic_params(np.random.default_rng(0), 0.0)
    for col, value in ((8, 0.0), (11, 5.0), (13, 0.0), (13, 0.7), (11, -0.1)):
        bad = sw.copy()
        bad[col] = value
        with pytest.raises(ValueError, match="hyperbolic swirls"):
            csw.as_swirls(bad[None])
    env = kswap(0, n=1, ks=(6,))[0]
    d = mapping.fit("cdiff", env.src, env.dst).to_dict()
    hyp = [k for k, row in enumerate(d["params"]["swirls"]) if row[12] > 0]
    assert hyp
    d["params"]["swirls"][hyp[0]][13] = 0.9
    with pytest.raises(mapping.MappingError, match="swirls"):
        mapping.from_dict(json.loads(json.dumps(d)))


def test_a_hyperbolic_swirl_stays_near_the_keypoints() -> None:
    # a close pair, its neighbours far along the axis: the keypoints alone would allow a
    # ramp 4 wide (a disc reaching ~55 r_c); the reach cap keeps it within 1.5 x their extent
    Q = np.array([[0.30, 0.30, 0.30], [0.40, 0.30, 0.30], [0.35, 0.30, 0.60], [0.35, 0.30, 0.00]])
    G = Q.copy()
    G[[0, 1]] = G[[1, 0]]
    out = csw._hyperbolic_swirl(Q, G, 0, 1)
    assert out is not None
    sw = out[0]
    ext = float(np.linalg.norm(Q.max(0) - Q.min(0)))
    rc = math.sqrt(sw[8])
    assert rc * math.exp(sw[12]) <= csw._HYP_REACH * ext * (1 + 1e-12)
    np.testing.assert_allclose(cref.swirl_numpy(Q, None, sw)[0], G, rtol=0, atol=1e-12)
    # beyond the reach nothing moves
    rng = np.random.default_rng(0)
    X = _points_at(sw, rng.uniform(sw[12], sw[12] + 3.0, 500), rng)
    np.testing.assert_allclose(cref.swirl_numpy(X, None, sw)[0], X, rtol=0, atol=1e-15)
    # the disc lies within |y - o| <= r_c e^delta1 (<= 1.5 x the extent): outside, nothing moves
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    far = sw[:3] + d * rc * math.exp(sw[12]) * rng.uniform(1.0 + 1e-9, 3.0, (500, 1))
    np.testing.assert_allclose(cref.swirl_numpy(far, None, sw)[0], far, rtol=0, atol=1e-14)
