"""The certified map "cdiff": exactness, the certificate, degenerate inputs, fast vs numpy."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mapping
from mapping import _kernels, quat
from mapping.certified import Certificate, CertifiedMap, fit_cdiff, position_numpy
from tests.mapping.conftest import swirl_map

HYP = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _random_pair(rng: np.random.Generator, K: int) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(0.1, 0.6, (K, 3)), rng.uniform(0.1, 0.6, (K, 3))


def _grid(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def _check_certificate(m: CertifiedMap, X: np.ndarray) -> None:
    """The certificate's claims hold on the points X (N, 3)."""
    c = m.certificate
    assert isinstance(c, Certificate) and c.valid
    assert all(0 <= L < 1 for L in c.step_lipschitz)
    assert c.affine_det > 0 and c.det_lower_bound > 0
    J = m.jacobian(X)
    det = np.linalg.det(J)
    assert det.min() > 0
    assert det.min() >= c.det_lower_bound * (1 - 1e-9)
    assert np.linalg.norm(J, 2, axis=(1, 2)).max() <= c.gradient_bound * (1 + 1e-9)
    # every step's displacement gradient stays below its certified bound
    for s in range(m.n_steps):
        E = X[:, None, :] - m.C[s][None]
        k = np.exp(-m.c2[s] * (E**2).sum(-1))
        D = np.einsum("ka,nkb->nab", m.W[s], -2 * m.c2[s] * k[..., None] * E)
        assert np.linalg.norm(D, 2, axis=(1, 2)).max() <= c.step_lipschitz[s] * (1 + 1e-9)


# -- exactness and the certificate --------------------------------------------------------------
@pytest.mark.parametrize("K", [1, 2, 3, 4, 5, 6, 8, 12, 20, 32, 50])
def test_interpolates_any_k_with_a_valid_certificate(K: int) -> None:
    rng = np.random.default_rng(100 + K)
    src = rng.uniform(0.1, 0.6, (K, 3))
    # a rigid motion plus per-keypoint perturbations (the kperturbed protocol's shape)
    R = quat.rotvec_matrix(np.array([0.1, -0.3, 0.4]))
    dst = src @ R.T + [0.05, -0.02, 0.1] + rng.uniform(-0.04, 0.04, (K, 3))
    m = mapping.fit("cdiff", src, dst)
    assert isinstance(m, CertifiedMap) and m.method == "cdiff"
    assert m.report.error_max_m <= 1e-4
    assert np.linalg.norm(m.position(src) - dst, axis=1).max() <= 1e-4
    assert m.report.converged
    _check_certificate(m, _grid(src.min(0) - 0.05, src.max(0) + 0.05, 9))
    q = mapping.quality(m, 0.1, 0.6, spacing=0.05)
    assert not q.folds and q.min_det > 0


def test_k1_is_a_translation_and_k2_a_similarity() -> None:
    m = fit_cdiff(np.array([[0.1, 0.2, 0.3]]), np.array([[0.4, 0.1, 0.0]]))
    assert m.n_steps == 0
    np.testing.assert_allclose(m.jacobian(np.zeros(3)), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(m.position([0.0, 0.0, 0.0]), [0.3, -0.1, -0.3], atol=1e-15)
    src = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    dst = np.array([[0.2, 0.2, 0.2], [0.2, 0.4, 0.2]])
    m = fit_cdiff(src, dst)
    assert m.n_steps == 0 and m.report.error_max_m < 1e-12
    J = m.jacobian(np.array([0.5, 0.5, 0.5]))
    # a similarity: gradient = the lower bound (ratio 1) everywhere
    np.testing.assert_allclose(np.linalg.svd(J, compute_uv=False), [2.0, 2.0, 2.0], rtol=1e-12)


@HYP
@given(
    seed=st.integers(0, 2**31 - 1),
    K=st.integers(3, 8),
    spread=st.floats(0.05, 0.5),
)
def test_certificate_holds_on_a_dense_grid(seed: int, K: int, spread: float) -> None:
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.0, spread, (K, 3))
    dst = rng.uniform(0.0, spread, (K, 3)) + rng.uniform(-0.2, 0.2, 3)
    if min(np.linalg.norm(src[i] - src[j]) for i in range(K) for j in range(i)) < 1e-3 * spread:
        return  # nearly coincident: covered by its own test
    try:
        m = fit_cdiff(src, dst)
    except mapping.MappingError as exc:
        assert "lower bound" in str(exc) or "gradient of at least" in str(exc)
        return
    assert m.report.error_max_m <= 1e-4
    lo, hi = src.min(0) - 0.3 * spread, src.max(0) + 0.3 * spread
    _check_certificate(m, _grid(lo, hi, 14))


@HYP
@given(seed=st.integers(0, 2**31 - 1), K=st.integers(4, 12), noise=st.floats(0.0, 0.02))
def test_certificate_holds_for_swapped_keypoints(seed: int, K: int, noise: float) -> None:
    # swaps are what the (hyperbolic) swirls are for: random layouts rarely have one
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.1, 0.6, (K, 3))
    if min(np.linalg.norm(src[i] - src[j]) for i in range(K) for j in range(i)) < 0.02:
        return  # nearly coincident: covered by its own test
    R = quat.rotvec_matrix(rng.normal(0.0, 0.3, 3))
    dst = (src - 0.35) @ R.T + 0.35 + rng.normal(0.0, noise + 1e-12, (K, 3))
    a, b = rng.choice(K, size=2, replace=False)
    dst[[a, b]] = dst[[b, a]]
    m = fit_cdiff(src, dst)
    assert m.report.error_max_m <= 1e-4
    _check_certificate(m, _grid(src.min(0) - 0.1, src.max(0) + 0.1, 14))


@HYP
@given(seed=st.integers(0, 2**31 - 1), K=st.integers(1, 12), sigma=st.floats(0.02, 0.3))
def test_lipschitz_bound_is_an_upper_bound(seed: int, K: int, sigma: float) -> None:
    rng = np.random.default_rng(seed)
    C = rng.uniform(0.0, 0.5, (K, 3))
    W = rng.normal(0.0, 0.05, (K, 3))
    upper, seen, _ = _kernels.cdiff().lipschitz_bound(C, W, sigma, 0.25, 0.0, 60_000)
    assert seen <= upper * (1 + 1e-9)
    X = np.concatenate(
        [
            _grid(C.min(0) - 2 * sigma, C.max(0) + 2 * sigma, 25),
            (C[:, None, :] + rng.normal(0, sigma, (K, 200, 3))).reshape(-1, 3),
        ]
    )
    E = X[:, None, :] - C[None]
    k = np.exp(-(E**2).sum(-1) / (2 * sigma**2))
    D = np.einsum("ka,nkb->nab", W, -k[..., None] * E / sigma**2)
    assert np.linalg.norm(D, 2, axis=(1, 2)).max() <= upper * (1 + 1e-9)


@HYP
@given(seed=st.integers(0, 2**31 - 1), K=st.integers(2, 7))
def test_jacobian_matches_finite_differences(seed: int, K: int) -> None:
    rng = np.random.default_rng(seed)
    m = fit_cdiff(*_random_pair(rng, K))
    X = rng.uniform(0.0, 0.7, (20, 3))
    J = m.jacobian(X)
    h = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (m.position(X + e) - m.position(X - e)) / (2 * h)
        np.testing.assert_allclose(J[:, :, a], fd, atol=1e-5 * max(1.0, np.abs(J).max()))


def test_swapped_keypoints_get_an_uncrossing_swirl() -> None:
    from server.bench.mapping_protocols_k import kswap

    envs = kswap(seed=3, n=1, ks=(6, 9))
    for e in envs:
        m = fit_cdiff(e.src, e.dst)
        assert m.report.error_max_m <= 1e-4
        q = mapping.quality(m, e.lo, e.hi, spacing=0.04)
        assert q.min_det > 0 and not q.folds
        assert q.gradient_ratio < 4.0  # kswap median ~1.9 (see mapping/README.md)
    # a pure swap of two keypoints among fixed ones needs the swirl
    src = np.array(
        [[0.2, 0.2, 0.2], [0.4, 0.2, 0.2], [0.3, 0.4, 0.2], [0.3, 0.3, 0.4], [0.5, 0.5, 0.5]]
    )
    dst = src.copy()
    dst[[0, 1]] = dst[[1, 0]]
    m = fit_cdiff(src, dst)
    assert m.Sw.shape[0] >= 1 and "swirl" in m.report.details["affine"]
    assert m.report.error_max_m <= 1e-4
    assert np.linalg.norm(m.position(src) - dst, axis=1).max() <= 1e-4
    X = _grid(src.min(0) - 0.1, src.max(0) + 0.1, 12)
    _check_certificate(m, X)
    Y, J = m.reference(X)
    np.testing.assert_allclose(m.position(X), Y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jacobian(X), J, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.inverse_position(Y), X, atol=1e-9)
    r = mapping.from_dict(json.loads(json.dumps(m.to_dict())))
    np.testing.assert_allclose(r.position(X), Y, rtol=0, atol=1e-12)


def test_mirror_images_are_mapped_without_folding() -> None:
    rng = np.random.default_rng(7)
    found = 0
    for _ in range(60):
        src, dst = _random_pair(rng, 4)
        o = np.linalg.det(src[1:] - src[0]) * np.linalg.det(dst[1:] - dst[0])
        if o >= 0:
            continue
        found += 1
        m = fit_cdiff(src, dst)
        assert m.report.error_max_m <= 1e-4
        q = mapping.quality(m, 0.1, 0.6, spacing=0.05)
        assert q.min_det > 0 and not q.folds and not q.orientation_reversing
        if found == 4:
            break
    assert found == 4


def test_gradient_ratio_on_simulation2_like_keypoints() -> None:
    """Median of max_gradient / lower bound over 12 random K = 4 environments stays low."""
    rng = np.random.default_rng(11)
    ratios = []
    for _ in range(12):
        src, dst = _random_pair(rng, 4)
        q = mapping.quality(fit_cdiff(src, dst), 0.1, 0.6, spacing=0.04)
        ratios.append(q.gradient_ratio)
    assert np.median(ratios) < 1.8


# -- degenerate inputs ------------------------------------------------------------------------
def test_collinear_and_coplanar_keypoints_fall_back_to_the_similarity() -> None:
    src = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
    dst = np.array([[0.0, 0, 0], [0.1, 0.05, 0], [0.2, 0, 0.02], [0.3, 0.01, 0]])
    m = fit_cdiff(src, dst)
    assert m.report.error_max_m <= 1e-4 and m.report.details["affine"] != "affine"
    _check_certificate(m, _grid(src.min(0) - 0.1, src.max(0) + 0.1, 10))
    # Experiment 1's right-arm square is coplanar
    src = np.array([[0.5, 0.2, 1.2], [0.7, 0.2, 1.2], [0.7, 0.4, 1.2], [0.5, 0.4, 1.2]])
    dst = np.array([[0.79, 0.48, 1.02], [0.55, 0.16, 1.22], [0.45, 0.41, 1.26], [0.68, 0.24, 1.02]])
    m = fit_cdiff(src, dst)
    assert m.report.error_max_m <= 1e-4
    q = mapping.quality(m, src.min(0) - 0.1, src.max(0) + 0.1, spacing=0.02)
    assert q.min_det > 0 and q.gradient_ratio < 2.0


def test_nearly_coincident_keypoints() -> None:
    rng = np.random.default_rng(5)
    src = rng.uniform(0.1, 0.6, (5, 3))
    src[1] = src[0] + [2e-5, 0, 0]
    # consistent goals (the close pair moves together): interpolated
    moves = np.array([[0, 0, 0], [0, 0, 0], [0.03, 0, 0], [0, 0.02, 0], [0, 0, -0.03]])
    dst = src + np.array([0.05, 0.0, 0.02]) + moves
    m = fit_cdiff(src, dst)
    assert m.report.error_max_m <= 1e-4
    # inconsistent goals: an exact map would need a gradient of ~1e4: a clear error ...
    bad = rng.uniform(0.1, 0.6, (5, 3))
    with pytest.raises(mapping.MappingError, match=r"keypoints 0 and 1 .* gradient of at least"):
        fit_cdiff(src, bad)
    # ... or, with a limit, the best map under it and its residuals
    m = fit_cdiff(src, bad, max_gradient=5.0)
    assert m.report.details["limited"] and not m.report.converged
    assert m.report.details["gradient_estimate"] <= 5.0
    assert "max_gradient" in m.report.message
    _check_certificate(m, _grid(src.min(0) - 0.05, src.max(0) + 0.05, 9))


def test_gradient_limit_returns_the_best_map_under_it() -> None:
    rng = np.random.default_rng(3)
    src, dst = _random_pair(rng, 6)
    exact = fit_cdiff(src, dst)
    g = exact.report.details["gradient_estimate"]
    assert not exact.report.details["limited"]
    # a limit above the exact map's gradient changes nothing
    same = fit_cdiff(src, dst, max_gradient=2 * g)
    assert not same.report.details["limited"] and same.report.error_max_m <= 1e-4
    lim = fit_cdiff(src, dst, max_gradient=0.7 * g)
    d = lim.report.details
    assert d["limited"] and d["gradient_estimate"] <= 0.7 * g
    assert d["exact_gradient_estimate"] == pytest.approx(g)
    assert 0.0 <= d["blend"] < 1.0
    assert lim.report.error_max_m > 1e-4 and len(lim.report.errors_m) == 6
    np.testing.assert_allclose(
        lim.report.errors_m, np.linalg.norm(lim.position(src) - dst, axis=1), atol=1e-12
    )


# -- orientation ------------------------------------------------------------------------------
def test_orientations_are_interpolated_exactly() -> None:
    rng = np.random.default_rng(9)
    for K in (1, 2, 5):
        src, dst = _random_pair(rng, K)
        sq = quat.normalize(rng.normal(size=(K, 4)))
        dq = quat.normalize(rng.normal(size=(K, 4)))
        m = mapping.fit("cdiff", src, dst, src_wxyz=sq, dst_wxyz=dq)
        assert m.maps_orientation
        # (arccos resolves angles to ~3e-8 rad near 0: the floor of this measurement)
        assert m.report.orientation_error_max_rad < 1e-7
        assert quat.angle_between(m.orientation(src, sq), dq).max() < 1e-7
        # smooth: nearby poses map to nearby orientations
        q1 = m.orientation(src[0] + 1e-4, sq[0])
        assert quat.angle_between(q1, dq[0]) < 1e-2
    m = fit_cdiff(src, dst)
    assert not m.maps_orientation
    np.testing.assert_allclose(m.orientation(src[0], sq[0]), quat.canonical(sq[0]))


# -- fast path vs numpy reference, inverse, serialisation -----------------------------------
def _fitted() -> tuple[CertifiedMap, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(21)
    K = 7
    src, dst = _random_pair(rng, K)
    sq = quat.normalize(rng.normal(size=(K, 4)))
    dq = quat.normalize(rng.normal(size=(K, 4)))
    m = fit_cdiff(src, dst, sq, dq)
    X = rng.uniform(-0.2, 0.9, (300, 3))
    Q = quat.normalize(rng.normal(size=(300, 4)))
    return m, X, Q


def test_fast_and_numpy_paths_agree() -> None:
    m, X, Q = _fitted()
    Y_ref, J_ref, O_ref = m.reference(X, Q)
    assert _kernels.enabled()
    np.testing.assert_allclose(m.position(X), Y_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jacobian(X), J_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.orientation(X, Q), quat.canonical(O_ref), rtol=0, atol=1e-12)
    p, q = m.pose(X[0], Q[0])
    np.testing.assert_allclose(p, Y_ref[0], atol=1e-12)
    np.testing.assert_allclose(q, quat.canonical(O_ref[0]), atol=1e-12)
    _kernels.set_enabled(False)
    try:
        np.testing.assert_allclose(m.position(X), Y_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.jacobian(X[:5]), J_ref[:5], rtol=0, atol=1e-12)
        Xi = m.inverse_position(m.position(X[:5]))
        np.testing.assert_allclose(Xi, X[:5], atol=1e-9)
    finally:
        _kernels.set_enabled(True)
    # the plain-Python kernels compute the same as the compiled ones
    py, jit = _kernels.python(_kernels.cdiff()), _kernels.cdiff()
    Yp, Jp = np.empty((5, 3)), np.empty((5, 3, 3))
    py.eval_points(X[:5], m.M, m.b, m.Sw, m.C, m.W, m.c2, True, Yp, Jp)
    np.testing.assert_allclose(Yp, Y_ref[:5], atol=1e-12)
    np.testing.assert_allclose(Jp, J_ref[:5], atol=1e-12)
    rng = np.random.default_rng(2)
    C, W = rng.uniform(0, 0.3, (3, 3)), rng.normal(0, 0.05, (3, 3))
    a = py.lipschitz_bound(C, W, 0.1, 0.5, 0.0, 5000)
    b = jit.lipschitz_bound(C, W, 0.1, 0.5, 0.0, 5000)
    np.testing.assert_allclose(a[:2], b[:2], rtol=1e-12)
    assert position_numpy is not None


def test_inverse_round_trip() -> None:
    m, X, _ = _fitted()
    Y = m.position(X)
    np.testing.assert_allclose(m.inverse_position(Y), X, atol=1e-9)
    np.testing.assert_allclose(m.inverse_position(Y[3]), X[3], atol=1e-9)


def test_serialisation_round_trip() -> None:
    m, X, Q = _fitted()
    d = json.loads(json.dumps(m.to_dict()))
    assert d["kind"] == "cdiff" and d["version"] == 1
    r = mapping.from_dict(d)
    assert isinstance(r, CertifiedMap) and r.certificate == m.certificate
    np.testing.assert_allclose(r.position(X), m.position(X), rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.jacobian(X), m.jacobian(X), rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.orientation(X, Q), m.orientation(X, Q), rtol=0, atol=1e-12)
    assert r.report.errors_m == m.report.errors_m
    # a tampered certificate is refused
    d["params"]["certificate"]["step_lipschitz"][0] = 1.5
    with pytest.raises(mapping.MappingError, match="certificate"):
        mapping.from_dict(d)
    del d["params"]["weights"]
    with pytest.raises(mapping.MappingError, match="malformed"):
        mapping.from_dict(d)


# -- options ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("mu", 0.0),
        ("mu", 1.0),
        ("mu", "x"),
        ("tol_m", -1.0),
        ("max_iterations", 0),
        ("width", "wide"),
        ("width", -1.0),
        ("affine", "projective"),
        ("max_gradient", 0.0),
        ("orientation_width", float("nan")),
        ("lipschitz_rel_tol", 0.0),
    ],
)
def test_bad_option_values_name_the_option(option: str, value: object) -> None:
    src, dst = _random_pair(np.random.default_rng(0), 4)
    with pytest.raises(mapping.MappingError, match=option):
        mapping.fit("cdiff", src, dst, **{option: value})


def test_unknown_option_and_fixed_choices() -> None:
    src, dst = _random_pair(np.random.default_rng(1), 5)
    with pytest.raises(mapping.MappingError, match="unknown option"):
        mapping.fit("cdiff", src, dst, rho=3.0)
    for affine in ("similarity", "rigid", "affine"):
        m = mapping.fit("cdiff", src, dst, affine=affine, width=1.0)
        assert m.report.error_max_m <= 1e-4 and m.certificate.valid


def test_exported_names() -> None:
    for name in ("Certificate", "CertifiedMap", "fit_cdiff", "choose_method"):
        assert name in mapping.__all__ and getattr(mapping, name) is not None


def test_many_keypoint_protocols_are_seeded_and_registered() -> None:
    from server.bench import mapping_protocols_k as mk
    from server.bench.mapping_protocols import PROTOCOLS

    for name in ("kperturbed", "kswap"):
        assert name in PROTOCOLS
        a, b = mk.PROTOCOLS[name](0), mk.PROTOCOLS[name](0)
        assert len(a) == len(b) > 0
        for ea, eb in zip(a, b, strict=True):
            np.testing.assert_array_equal(ea.src, eb.src)
            np.testing.assert_array_equal(ea.dst, eb.dst)
    kp = mk.kperturbed(seed=1, n=2)
    assert sorted({e.src.shape[0] for e in kp}) == [8, 16, 32]
    for e in kp:
        d = np.linalg.norm(e.src[:, None] - e.src[None], axis=-1) + np.eye(len(e.src))
        assert d.min() >= 0.04 and (e.src >= 0.1).all() and (e.src <= 0.6).all()
    ks = mk.kswap(seed=1, n=1)
    assert sorted(e.src.shape[0] for e in ks) == list(range(6, 13))


def _ring_swirl_params(rng: np.random.Generator) -> np.ndarray:
    """A random ring swirl (c_q > 0): o, unit w, theta0, c_rho >= 0, r0^2, c_z, c_q."""
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    r0 = rng.uniform(0.03, 0.2)
    c_q = 0.5 / (2.0 * r0 * rng.uniform(0.3, 1.2) * r0) ** 2
    return np.concatenate(
        [
            rng.uniform(0.2, 0.4, 3),
            w,
            [rng.uniform(-np.pi, np.pi), rng.choice([0.0, 2.0]) * c_q * r0 * r0, r0 * r0],
            [0.5 / (rng.uniform(0.3, 1.2) * r0) ** 2, c_q],
        ]
    )


@pytest.mark.parametrize("seed", range(6))
def test_ring_swirl_is_volume_preserving_and_within_its_bound(seed: int) -> None:
    from mapping.certified import swirl_gradient_bound, swirl_numpy

    rng = np.random.default_rng(seed)
    sw = _ring_swirl_params(rng)
    r0 = float(np.sqrt(sw[8]))
    X = sw[:3] + rng.normal(0.0, 1.5 * r0, (4000, 3))
    Y, J = swirl_numpy(X, np.broadcast_to(np.eye(3), (X.shape[0], 3, 3)).copy(), sw)
    np.testing.assert_allclose(np.linalg.det(J), 1.0, atol=1e-9)
    assert np.linalg.norm(J, 2, axis=(1, 2)).max() <= swirl_gradient_bound(sw)
    # the Jacobian is the derivative of the swirl
    h = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (swirl_numpy(X + e, None, sw)[0] - swirl_numpy(X - e, None, sw)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, :, a], fd, atol=1e-5 * max(1.0, np.abs(J).max()))
    # the compiled kernel agrees with the numpy reference; the inverse turns back
    m = swirl_map(sw, X, Y)
    np.testing.assert_allclose(m.position(X), Y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jacobian(X), J, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.inverse_position(Y[:200]), X[:200], atol=1e-9)


def test_ring_swirl_turns_the_pair_onto_its_goals() -> None:
    from mapping.cdiff.reference import swirl_numpy
    from mapping.cdiff.swirls import _ring_swirl

    rng = np.random.default_rng(11)
    Q = rng.uniform(0.1, 0.6, (7, 3))
    G = Q.copy()
    G[[1, 4]] = G[[4, 1]]
    sw = _ring_swirl(Q, G, 1, 4)
    assert sw is not None and sw[10] > 0
    Y = swirl_numpy(Q, None, sw)[0]
    # the pair's difference is turned exactly onto its goals' difference
    np.testing.assert_allclose(Y[1] - Y[4], G[1] - G[4], atol=1e-9)


@pytest.mark.parametrize("columns", [10, 11])
def test_old_swirl_rows_load_with_their_profile(columns: int) -> None:
    from mapping.cdiff.swirls import _best_swirl, as_swirls, swirl_gradient_bound

    rng = np.random.default_rng(5)
    src = np.array(
        [[0.2, 0.2, 0.2], [0.4, 0.2, 0.2], [0.3, 0.4, 0.2], [0.3, 0.3, 0.4], [0.5, 0.5, 0.5]]
    )
    dst = src.copy()
    dst[[0, 1]] = dst[[1, 0]]
    m = fit_cdiff(src + rng.normal(0, 1e-3, src.shape), dst)
    d = m.to_dict()
    # rows as saved before the c_q column (10: an axis-Gaussian swirl) or before the
    # hyperbolic columns (11: a ring swirl)
    sw = _best_swirl(src, dst, 0, 1) if columns == 10 else _ring_swirl_params(rng)
    assert sw is not None
    row = sw[:columns]
    d["params"]["swirls"] = [row.tolist()]
    d["params"]["certificate"]["swirl_gradient_bounds"] = [swirl_gradient_bound(row)]
    r = mapping.from_dict(json.loads(json.dumps(d)))
    assert r.Sw.shape == (1, 14)
    np.testing.assert_array_equal(r.Sw[0, :columns], row)
    assert (r.Sw[0, columns:] == 0).all()
    np.testing.assert_array_equal(as_swirls(row[None]), r.Sw)
    X = _grid(src.min(0) - 0.1, src.max(0) + 0.1, 6)
    Y, J = r.reference(X)
    np.testing.assert_allclose(r.position(X), Y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.jacobian(X), J, rtol=0, atol=1e-12)


def test_a_certificate_that_does_not_match_its_swirls_is_refused() -> None:
    src = np.array(
        [[0.2, 0.2, 0.2], [0.4, 0.2, 0.2], [0.3, 0.4, 0.2], [0.3, 0.3, 0.4], [0.5, 0.5, 0.5]]
    )
    dst = src.copy()
    dst[[0, 1]] = dst[[1, 0]]
    d = fit_cdiff(src, dst).to_dict()
    assert d["params"]["swirls"]
    d["params"]["swirls"][0][6] *= 3.0  # a steeper turn than the certificate says
    with pytest.raises(mapping.MappingError, match="certificate"):
        mapping.from_dict(d)


def test_trimmed_rigid_ignores_a_swapped_pair() -> None:
    from mapping.cdiff.search import _trimmed_rigid

    rng = np.random.default_rng(2)
    src = rng.uniform(0.1, 0.6, (8, 3))
    R = quat.rotvec_matrix(np.array([0.1, -0.2, 0.3]))
    dst = src @ R.T + 0.05
    dst[[2, 6]] = dst[[6, 2]]
    M, b = _trimmed_rigid(src, dst)
    np.testing.assert_allclose(M, R, atol=1e-9)
    np.testing.assert_allclose(b, 0.05, atol=1e-9)
