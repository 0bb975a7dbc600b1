"""Analytic Jacobians against central finite differences, every method and option; the
compiled kernels against the numpy reference to 1e-12."""

from __future__ import annotations

import numpy as np
import pytest

import mapping
from mapping import _kernels

from .conftest import EXP1_LEFT, EXP1_RIGHT, random_layout, random_quats

CASES = [
    ("diff", {}),
    ("diff", {"mu": 0.9}),
    ("diff", {"backtrack": False}),
    ("rdiff", {}),
    ("rdiff", {"center": "origin"}),
    ("tadiff", {}),
    ("tadiff", {"twist": "paper"}),
    ("tadiff", {"reflections": False, "rho_sig": 25.0}),
    ("kabsch", {}),
    ("affine", {}),
    ("tps", {}),
]


def _fd(m, P, h=1e-6):
    cols = [(m._position(P + h * e) - m._position(P - h * e)) / (2 * h) for e in np.eye(3)]
    return np.stack(cols, axis=-1)


@pytest.fixture(scope="module")
def maps():
    src, dst = random_layout(21, k=5)
    sq, dq = random_quats(21, k=5)
    out = {}
    for method, opts in CASES:
        out[(method, tuple(opts.items()))] = mapping.fit(
            method, src, dst, src_wxyz=sq, dst_wxyz=dq, **opts
        )
    return out


@pytest.mark.parametrize(("method", "opts"), CASES)
def test_jacobian_matches_central_differences(maps, method, opts):
    m = maps[(method, tuple(opts.items()))]
    rng = np.random.default_rng(5)
    P = rng.uniform(0.0, 0.7, (200, 3))
    J = m.jacobian(P)
    Jfd = _fd(m, P)
    scale = np.maximum(1.0, np.abs(J).max(axis=(1, 2)))[:, None, None]
    assert np.max(np.abs(J - Jfd) / scale) < 1e-6


@pytest.mark.parametrize("method", ["diff", "rdiff", "tadiff"])
def test_jacobian_exp1_both_directions(method):
    for s, d in ((EXP1_RIGHT, EXP1_LEFT), (EXP1_LEFT, EXP1_RIGHT)):
        m = mapping.fit(method, s, d)
        P = np.random.default_rng(1).uniform(s.min(0) - 0.1, s.max(0) + 0.1, (100, 3))
        J = m.jacobian(P)
        assert np.max(np.abs(J - _fd(m, P))) < 1e-6 * max(1.0, np.abs(J).max())


STEP_CASES = [c for c in CASES if c[0] in ("diff", "rdiff", "tadiff")]


@pytest.mark.parametrize(("method", "opts"), STEP_CASES)
def test_kernels_match_numpy_reference(maps, method, opts):
    m = maps[(method, tuple(opts.items()))]
    assert _kernels.enabled()
    rng = np.random.default_rng(9)
    P = rng.uniform(-0.2, 0.9, (300, 3))
    Q = rng.normal(size=(300, 4))
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    np.testing.assert_allclose(m._position(P), m._position_numpy(P), rtol=0, atol=1e-12)
    np.testing.assert_allclose(m._jacobian(P), m._jacobian_numpy(P), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m._orientation(P, Q), m._orientation_numpy(P, Q), rtol=0, atol=1e-12)
    for i in range(5):
        pos, q = m.pose(P[i], Q[i])
        ref_q = m._orientation_numpy(P[i : i + 1], Q[i : i + 1])[0]
        ref_q = -ref_q if ref_q[0] < 0 else ref_q
        np.testing.assert_allclose(pos, m._position_numpy(P[i : i + 1])[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(q, ref_q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.position(P[i]), pos, rtol=0, atol=1e-15)


def test_numpy_path_when_kernels_disabled(maps):
    m = maps[("rdiff", ())]
    P = np.random.default_rng(2).uniform(0, 0.7, (20, 3))
    fast = m.position(P)
    _kernels.set_enabled(False)
    try:
        slow = m.position(P)
        slow1 = m.position(P[0])
    finally:
        _kernels.set_enabled(True)
    np.testing.assert_allclose(fast, slow, atol=1e-12)
    np.testing.assert_allclose(slow1, fast[0], atol=1e-12)
