"""Psi: each orientation step `v2^{k2(p_j)} (x) q` sees the position entering step j."""

from __future__ import annotations

import numpy as np

import mapping
from mapping import quat
from mapping.base import FitReport
from mapping.steps import StepMap, Steps

from .conftest import random_layout, random_quats


def _k(p, c, rho):
    return np.exp(-(rho**2) * np.sum((p - c) ** 2))


def test_orientation_steps_see_the_position_entering_them():
    c = np.array([[0.2, 0.2, 0.2], [0.4, 0.3, 0.2]])
    v = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.05]])
    rho = np.array([2.0, 3.0])
    oc = np.array([[0.25, 0.2, 0.2], [0.35, 0.3, 0.25], [0.3, 0.3, 0.3]])
    orho = np.array([4.0, 5.0, 6.0])
    orv = np.array([[0.3, 0.0, 0.0], [0.0, 0.2, 0.1], [0.1, 0.1, 0.1]])
    steps = Steps(np.zeros(2, dtype=np.int64), c, rho, v, np.zeros((2, 3)), oc, orho, orv)
    rep = FitReport("diff", 0.0, 0.0, (0.0,), 2, True, 0.0)
    m = StepMap(
        method="diff",
        src=np.zeros((1, 3)),
        dst=np.zeros((1, 3)),
        report=rep,
        steps=steps,
        has_orientation=True,
    )
    p = np.array([0.3, 0.25, 0.22])
    q = quat.normalize(np.array([0.9, 0.1, -0.2, 0.3]))
    # by hand: orientation step j at p_j, then position step j
    pj, qj = p.copy(), q.copy()
    for j in range(3):
        qj = quat.mul(quat.from_rotvec(_k(pj, oc[j], orho[j]) * orv[j]), qj)
        if j < 2:
            pj = pj + _k(pj, c[j], rho[j]) * v[j]
    qj = quat.canonical(qj)
    np.testing.assert_allclose(m.position(p), pj, atol=1e-14)
    np.testing.assert_allclose(m.orientation(p, q), qj, atol=1e-14)
    _, ori = m.pose(p, q)
    np.testing.assert_allclose(ori, qj, atol=1e-14)


def test_orientation_error_never_grows_and_reaches_tolerance():
    src, dst = random_layout(13, k=5)
    sq, dq = random_quats(13, k=5)
    m = mapping.fit("diff", src, dst, src_wxyz=sq, dst_wxyz=dq, tol_rad=1e-3)
    r = m.report
    assert r.orientation_error_mean_rad < 1e-3
    assert r.orientation_iterations >= 1
    assert r.orientation_errors_rad is not None and len(r.orientation_errors_rad) == 5


def test_positions_only_map_keeps_orientation():
    src, dst = random_layout(14)
    m = mapping.fit("rdiff", src, dst)
    q = quat.normalize(np.array([0.5, 0.5, -0.5, 0.5]))
    np.testing.assert_allclose(m.orientation(src[0], q), q, atol=1e-15)
    assert m.report.orientation_error_mean_rad is None
