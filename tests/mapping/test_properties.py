"""Properties: DIFF/R-DIFF never fold, errors never grow, keypoints replay to their goals,
inverse and serialisation round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mapping

from .conftest import random_layout, random_quats


def _layout_strategy(k_min=2, k_max=6):
    return st.tuples(st.integers(k_min, k_max), st.integers(0, 2**31 - 1))


def _layout(k, seed, spread=0.5):
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.1, 0.1 + spread, (k, 3))
    dst = rng.uniform(0.1, 0.1 + spread, (k, 3))
    return src, dst


def _spread_ok(P):
    d = np.linalg.norm(P[:, None] - P[None], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    return d.min() > 0.01


@pytest.mark.parametrize("method", ["diff", "rdiff"])
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=_layout_strategy(), mu=st.floats(0.2, 0.95))
def test_diff_and_rdiff_never_fold(method, case, mu):
    k, seed = case
    src, dst = _layout(k, seed)
    if not (_spread_ok(src) and _spread_ok(dst)):
        return
    m = mapping.fit(method, src, dst, mu=mu, max_iterations=60)
    q = mapping.quality(m, 0.0, 0.7, spacing=0.05)
    assert q.min_det > 0
    assert not q.folds
    assert not q.orientation_reversing
    # every step has det >= 1 - mu, so the composition has det >= (1 - mu)^J on the grid
    assert q.min_det >= (1.0 - mu) ** m.report.iterations * (1 - 1e-9)


@pytest.mark.parametrize("method", ["diff", "rdiff", "tadiff"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_error_never_grows(method, seed):
    src, dst = random_layout(seed, k=5)
    m = mapping.fit(method, src, dst, tol_m=1e-4)
    hist = np.array(m.report.details["error_history_m"])
    assert hist.size == m.report.iterations + 1
    assert np.all(np.diff(hist) <= 1e-15)
    # the history is the error of the fitted map after each composition
    assert hist[-1] == pytest.approx(m.report.error_mean_m, abs=1e-12)


@pytest.mark.parametrize("method", ["diff", "rdiff", "tadiff"])
def test_keypoints_replayed_to_goals(method):
    src, dst = random_layout(4, k=4)
    sq, dq = random_quats(4, k=4)
    m = mapping.fit(method, src, dst, src_wxyz=sq, dst_wxyz=dq, tol_m=1e-3, tol_rad=1e-3)
    r = m.report
    assert r.converged
    out = m.position(src)
    err = np.linalg.norm(out - dst, axis=1)
    np.testing.assert_allclose(err, r.errors_m, atol=1e-12)
    assert err.mean() < 1e-3
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(m.orientation(src, sq) * dq, axis=1)), 0, 1))
    assert ang.mean() < 1e-3
    assert r.orientation_error_mean_rad == pytest.approx(ang.mean(), abs=1e-9)
    # one pose at a time gives the same
    for k in range(4):
        p, _ = m.pose(src[k], sq[k])
        np.testing.assert_allclose(p, out[k], atol=1e-12)


@pytest.mark.parametrize("method", ["kabsch", "affine", "tps"])
def test_baseline_reports(method):
    src, dst = random_layout(5, k=6)
    m = mapping.fit(method, src, dst)
    err = np.linalg.norm(m.position(src) - dst, axis=1)
    np.testing.assert_allclose(err, m.report.errors_m, atol=1e-12)
    if method == "tps":
        assert err.max() < 1e-9


@pytest.mark.parametrize(
    ("method", "opts"),
    [
        ("diff", {}),
        ("rdiff", {}),
        ("tadiff", {}),
        ("tadiff", {"twist": "paper"}),
        ("kabsch", {}),
        ("affine", {}),
        ("tps", {}),
    ],
)
def test_serialisation_round_trip(method, opts):
    src, dst = random_layout(6, k=5)
    sq, dq = random_quats(6, k=5)
    m = mapping.fit(method, src, dst, src_wxyz=sq, dst_wxyz=dq, **opts)
    d = json.loads(json.dumps(m.to_dict()))
    assert d["format"] == "replica.map" and d["version"] == 1 and d["kind"] == m.kind
    m2 = mapping.from_dict(d)
    assert type(m2) is type(m)
    assert m2.method == m.method
    assert m2.report == m.report
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 0.7, (50, 3))
    Q = rng.normal(size=(50, 4))
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    np.testing.assert_allclose(m2.position(P), m.position(P), rtol=0, atol=1e-12)
    np.testing.assert_allclose(m2.jacobian(P), m.jacobian(P), rtol=0, atol=1e-12)
    np.testing.assert_allclose(m2.orientation(P, Q), m.orientation(P, Q), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(m2.src, m.src)


@pytest.mark.parametrize("method", ["diff", "rdiff", "tadiff", "kabsch", "affine"])
def test_inverse_round_trip(method):
    src, dst = random_layout(8, k=4)
    m = mapping.fit(method, src, dst)
    rng = np.random.default_rng(3)
    P = rng.uniform(0.15, 0.55, (100, 3))
    Y = m.position(P)
    X = m.inverse_position(Y)
    assert np.abs(m.position(X) - Y).max() <= 1e-9
    np.testing.assert_allclose(X, P, atol=1e-7)
    x1 = m.inverse_position(Y[0])
    assert x1.shape == (3,)
    np.testing.assert_allclose(m.position(x1), Y[0], atol=1e-9)
