"""`stop_on`: every keypoint within tol_m (default), or the paper's mean-error rule."""

from __future__ import annotations

import numpy as np
import pytest

import mapping
from mapping import MappingError

from .conftest import EXP1_LEFT, EXP1_RIGHT, random_layout


@pytest.mark.parametrize("method", ["diff", "rdiff", "tadiff"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stop_on_max_puts_every_keypoint_within_tol(method, seed):
    src, dst = random_layout(seed)
    m = mapping.fit(method, src, dst, max_iterations=300)
    if m.report.converged:
        assert m.report.error_max_m < 0.005
        err = np.linalg.norm(m.position(src) - dst, axis=1)
        assert err.max() < 0.005
    else:
        assert "max" in m.report.message
    assert m.report.details["stop_on"] == "max"


def test_exp1_tadiff_mean_rule_leaves_a_keypoint_far_off_and_default_does_not():
    # Why the option exists: the paper's rule stops on the mean, so one keypoint may stay
    # more than tol_m away (12.9 mm on Experiment 1), and a follower would settle there.
    mean = mapping.fit("tadiff", EXP1_LEFT, EXP1_RIGHT, stop_on="mean")
    strict = mapping.fit("tadiff", EXP1_LEFT, EXP1_RIGHT)
    assert mean.report.error_mean_m < 0.005 < mean.report.error_max_m
    assert strict.report.error_max_m < 0.005
    assert strict.report.iterations >= mean.report.iterations


def test_stop_on_rejects_unknown_rule():
    src, dst = random_layout(3)
    with pytest.raises(MappingError, match="stop_on"):
        mapping.fit("diff", src, dst, stop_on="median")


def test_stop_on_survives_serialisation():
    m = mapping.fit("rdiff", EXP1_LEFT, EXP1_RIGHT, stop_on="mean")
    again = mapping.from_dict(m.to_dict())
    p = np.random.default_rng(5).uniform(0.4, 0.8, (50, 3))
    np.testing.assert_allclose(again.position(p), m.position(p), atol=1e-12)
