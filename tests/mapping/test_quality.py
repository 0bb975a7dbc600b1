"""quality(): grid, gradient, determinant, lower bound."""

from __future__ import annotations

import numpy as np
import pytest

import mapping
from mapping.quality import grid, lipschitz_lower_bound


def test_grid_includes_both_ends():
    g = grid(0.1, 0.6, 0.02)
    assert g.shape == (26**3, 3)
    assert g.min() == pytest.approx(0.1) and g.max() == pytest.approx(0.6)
    g2 = grid([0, 0, 0], [0.1, 0.2, 0.0], 0.05)
    assert g2.shape == (3 * 5 * 1, 3)


def test_lower_bound():
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    dst = np.array([[0.0, 0, 0], [3.0, 0, 0], [0, 1.0, 0]])
    assert lipschitz_lower_bound(src, dst) == pytest.approx(3.0)
    assert lipschitz_lower_bound(src[:1], dst[:1]) == 0.0


def test_quality_of_a_scaling():
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    m = mapping.fit("affine", src, 2.0 * src + 0.1)
    q = mapping.quality(m, 0.0, 1.0, spacing=0.25)
    assert q.max_gradient == pytest.approx(2.0)
    assert q.min_det == pytest.approx(8.0)
    assert not q.folds and not q.orientation_reversing
    assert q.lipschitz_lower_bound == pytest.approx(2.0)
    assert q.gradient_ratio == pytest.approx(1.0)
    assert q.n_points == 125


def test_quality_detects_rank_deficient_affine():
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [1.0, 1.0, 0]])  # coplanar
    dst = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [1.0, 1.0, 0.0]])
    m = mapping.fit("affine", src, dst)
    q = mapping.quality(m, 0.0, 1.0, spacing=0.5)
    assert q.min_det == pytest.approx(0.0, abs=1e-12)
    assert q.folds


def test_quality_fields_are_floats():
    src = np.random.default_rng(0).uniform(0.1, 0.6, (4, 3))
    dst = np.random.default_rng(1).uniform(0.1, 0.6, (4, 3))
    q = mapping.quality(mapping.fit("diff", src, dst), 0.1, 0.6, spacing=0.1)
    d = q.to_dict()
    for key in ("max_gradient", "min_det", "lipschitz_lower_bound", "gradient_ratio"):
        assert isinstance(d[key], float)
    # The ratio is what it says, against a lower bound computed here from the keypoints.
    i, j = np.triu_indices(4, 1)
    lb = max(np.linalg.norm(dst[i] - dst[j], axis=1) / np.linalg.norm(src[i] - src[j], axis=1))
    assert q.lipschitz_lower_bound == pytest.approx(lb, rel=1e-12)
    assert q.gradient_ratio == pytest.approx(q.max_gradient / lb, rel=1e-12)
    # An affine map's Jacobian is constant, so its max gradient over any grid is the true
    # one, which no map through the same keypoints can beat: the ratio is >= 1.
    qa = mapping.quality(mapping.fit("affine", src, dst), 0.1, 0.6, spacing=0.1)
    assert qa.lipschitz_lower_bound == pytest.approx(lb, rel=1e-12)
    assert qa.gradient_ratio >= 1.0 - 1e-9
