"""TA-DIFF: the twists, reflections, Table I's ranges, Simulation 2 on a few environments."""

from __future__ import annotations

import numpy as np
import pytest

import mapping
from mapping import tadiff
from mapping.twisted_affine import TwistedAffine, twist, twist_jacobian

from .conftest import random_layout


@pytest.mark.parametrize(("phi0", "theta0"), [(np.pi, 0.0), (0.0, np.pi), (np.pi, np.pi)])
@pytest.mark.parametrize("rho", [5.0, 20.0, 50.0])
def test_true_twist_has_unit_determinant(phi0, theta0, rho):
    X = np.random.default_rng(0).uniform(-0.4, 0.4, (2000, 3))
    J = twist_jacobian(X, "true", phi0, theta0, rho)
    np.testing.assert_allclose(np.linalg.det(J), 1.0, atol=1e-9)
    h = 1e-6
    fd = np.stack(
        [
            (
                twist(X + h * e, "true", phi0, theta0, rho)
                - twist(X - h * e, "true", phi0, theta0, rho)
            )
            / (2 * h)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    assert np.abs(fd - J).max() < 1e-6 * max(1.0, np.abs(J).max())


def test_paper_twist_folds():
    """The appendix's matrix is a projection: two points map to one, det <= 0 on a plane."""
    rho = 10.0
    a = np.array([[0.0, -0.1, 0.05]])
    b = np.array([[0.0, 0.2, 0.05]])
    # at x = 0 the roll twist angle is pi/2: (x, y, z) -> (x, -z, z)
    np.testing.assert_allclose(
        twist(a, "paper", np.pi, 0.0, rho), twist(b, "paper", np.pi, 0.0, rho)
    )
    X = np.random.default_rng(1).uniform(-0.3, 0.3, (4000, 3))
    d = np.linalg.det(twist_jacobian(X, "paper", np.pi, 0.0, rho))
    assert d.min() < 0 < d.max()


def test_paper_twist_map_is_reported_as_folding():
    # a swapped layout: the best candidate twists, and the paper's twist folds
    src = np.array([[0.1, 0.1, 0.1], [0.5, 0.1, 0.1], [0.1, 0.5, 0.1], [0.1, 0.1, 0.5]])
    dst = src.copy()
    dst[[1, 2]] = dst[[2, 1]]
    found = False
    for seed in range(30):
        s, d = random_layout(seed)
        m = mapping.fit("tadiff", s, d, twist="paper")
        tw = m.report.details["twisted_affine"]
        if tw["phi_t0"] or tw["theta_t0"]:
            q = mapping.quality(m, 0.1, 0.6, spacing=0.04)
            found = found or q.folds
            m_true = mapping.fit("tadiff", s, d)
            assert not mapping.quality(m_true, 0.1, 0.6, spacing=0.04).folds
        if found:
            break
    assert found, "expected a folding paper-twist map among the seeds"


def test_reflection_is_orientation_reversing_not_a_fold():
    src, _ = random_layout(2)
    mirror = src.copy()
    mirror[:, 0] = 0.7 - mirror[:, 0]  # an exact mirror image
    m = mapping.fit("tadiff", src, mirror)
    q = mapping.quality(m, 0.1, 0.6, spacing=0.05)
    assert m.report.error_mean_m < 0.005
    assert q.orientation_reversing
    assert not q.folds
    assert q.max_det < 0
    m2 = mapping.fit("tadiff", src, mirror, reflections=False)
    assert not mapping.quality(m2, 0.1, 0.6, spacing=0.05).orientation_reversing


def test_twisted_affine_parameters_within_table1():
    for seed in range(5):
        src, dst = random_layout(seed)
        m = mapping.fit("tadiff", src, dst)
        t = m.report.details["twisted_affine"]
        assert all(0.5 <= a <= 2.0 for a in t["a"])
        assert all(0.0 <= s <= 1.0 for s in t["s"])
        for ang in (t["phi"], t["theta"], t["psi"]):
            assert -np.pi / 2 <= ang <= np.pi / 2
        assert set(t["r"]) <= {-1.0, 1.0}
        assert t["phi_t0"] in (0.0, np.pi) and t["theta_t0"] in (0.0, np.pi)
        # T is the centroid difference (means, not sums)
        np.testing.assert_allclose(t["t"], dst.mean(0) - src.mean(0))


def test_objective_gradient_and_kernel():
    rng = np.random.default_rng(0)
    W, G = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    A = np.clip(rng.normal(size=9), tadiff._LO, tadiff._HI)
    f, g = tadiff._objective(A, W, G)
    h = 1e-6
    fd = np.array(
        [
            (tadiff._objective(A + h * e, W, G)[0] - tadiff._objective(A - h * e, W, G)[0])
            / (2 * h)
            for e in np.eye(9)
        ]
    )
    np.testing.assert_allclose(g, fd, atol=1e-7)
    from mapping import _kernels

    fk, gk = _kernels.steps().ta_objective(A, W, G, tadiff._EPS2)
    assert fk == pytest.approx(f, abs=1e-14)
    np.testing.assert_allclose(gk, g, atol=1e-13)


def test_bounded_optimiser_kernel_matches_python():
    """The compiled bounded BFGS and its numpy twin take the same steps (rounding can split
    their paths after many iterations, so the full fits agree to 1 mm in F_TA)."""
    from mapping import _kernels

    rng = np.random.default_rng(0)
    W, G = rng.normal(size=(4, 3)) * 0.2, rng.normal(size=(4, 3)) * 0.2
    A0 = np.array([1.0, 1, 1, 0, 0, 0, 0, 0, 0])
    for it in (1, 3, 8):
        xk, _, nk = _kernels.steps().ta_minimize(
            A0, tadiff._LO, tadiff._HI, W, G, tadiff._EPS2, it, 1e-10, 1e-10
        )
        xp, _, n_p = tadiff.minimize_box(A0, W, G, maxiter=it)
        np.testing.assert_allclose(xk, xp, atol=1e-9)
        assert nk == n_p
    for seed in range(3):
        src, dst = random_layout(seed)
        _, f_k, _ = tadiff.fit_twisted_affine(
            src, dst, twist_mode="true", rho_sig=10.0, reflections=True, optimizer="bfgs"
        )
        _, f_p, _ = tadiff.fit_twisted_affine(
            src, dst, twist_mode="true", rho_sig=10.0, reflections=True, optimizer="python"
        )
        assert f_k == pytest.approx(f_p, abs=1e-3)


def test_prefix_round_trip():
    p = TwistedAffine(np.diag([1.0, 2.0, 0.5]), [0.1, 0.2, 0.3], [0, 0, 1], "true", np.pi, 0, 7.0)
    q = TwistedAffine.from_params(p.to_params())
    X = np.random.default_rng(0).uniform(0, 0.6, (10, 3))
    np.testing.assert_array_equal(p.position(X), q.position(X))


def test_simulation2_subset_all_succeed():
    for seed in range(8):
        rng = np.random.default_rng(seed)
        src, dst = rng.uniform(0.1, 0.6, (4, 3)), rng.uniform(0.1, 0.6, (4, 3))
        m = mapping.fit("tadiff", src, dst)
        assert m.report.converged and m.report.error_mean_m < 0.005
        assert not mapping.quality(m, 0.1, 0.6, spacing=0.05).folds
