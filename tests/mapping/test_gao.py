"""`fit("diff", variant="gao")` against figures of Gao et al.'s own code
(data/gao_diff_reference.json: their `iteration.mapping`, positions only, mu 0.6, beta fixed at
0.9, L-BFGS-B from bound / 10, stopped before a step whose bound divides by zero; Experiment 1
both ways and eight random K = 4 layouts).

Every case's step count agrees with theirs (so the 0.05 mm check runs on all ten). The compiled
path agrees to ~1e-12 m. scipy's numpy path (`REPLICA_MAPPING_NUMBA=0`) agrees to 1e-12 too
where numpy's `exp` is the C library's (as it was for the reference); numpy's AVX-512 `exp`
differs in the last bit for some arguments, the finite-difference gradient turns that into
~1e-7 relative changes of rho, and on the two longest layouts (seeds 0 and 6, 100 steps
across ~0.5 m) a few test points then move by up to 0.5 mm: the map itself is that sensitive,
so that path is checked to 0.05 mm only where its `exp` is the C library's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import mapping
from mapping import _kernels, gao
from mapping._lbfgsb import forward_step, lbfgsb_scalar

REFERENCE = json.loads((Path(__file__).parent / "data" / "gao_diff_reference.json").read_text())
CASES = {c["name"]: c for c in REFERENCE["cases"]}


def _fit(case: dict) -> mapping.Map:
    return mapping.fit("diff", case["src_m"], case["dst_m"], variant="gao")


@pytest.mark.parametrize("name", list(CASES))
def test_gao_variant_reproduces_their_code(name):
    case = CASES[name]
    m = _fit(case)
    assert m.report.iterations == case["steps"]
    # the first five steps: centres and rho
    for j, ref in enumerate(case["first_steps"]):
        np.testing.assert_allclose(m.steps.centre[j], ref["centre_m"], atol=1e-9)
        assert m.steps.rho[j] == pytest.approx(ref["rho_per_m"], rel=1e-9)
        np.testing.assert_allclose(m.steps.vec[j], ref["v_m"], atol=1e-12)  # beta v0
    mapped = m.position(np.array(case["test_points_m"]))
    err_mm = np.linalg.norm(mapped - np.array(case["mapped_test_points_m"]), axis=1) * 1e3
    assert err_mm.max() < 0.05
    assert m.report.details["steps_to_mean_tol"] == case["steps_to_mean_below_5mm"]
    np.testing.assert_allclose(
        np.array(m.report.errors_m) * 1e3, case["keypoint_error_mm"], atol=1e-6
    )


def test_experiment1_right_to_left_meets_the_mean_rule_at_86_steps():
    case = CASES["exp1_reverse"]  # right arm -> left arm
    m = _fit(case)
    hist = m.report.details["error_history_m"]
    assert m.report.details["steps_to_mean_tol"] == 86
    assert hist[85] >= 0.005 > hist[86]
    assert hist[86] * 1e3 == pytest.approx(3.28, abs=0.01)  # the 3.28 mm (paper: 3.26)


def test_exact_keypoints_stop_the_positions_instead_of_a_nan_map():
    case = CASES["1"]  # their code divides by zero at step 70 and returns a NaN map
    m = _fit(case)
    assert m.report.iterations == 69 < 100
    assert "divide by zero" in m.report.message
    assert max(m.report.errors_m) < 1e-15  # exact in their arithmetic, rounding in numpy's
    assert np.isfinite(m.position(np.array(case["test_points_m"]))).all()


def _numpy_exp_is_libm() -> bool:
    x = np.linspace(-30.0, 0.0, 20001)
    return bool(np.array_equal(np.exp(x), np.array([math.exp(v) for v in x])))


@pytest.mark.parametrize("name", ["exp1", "exp1_reverse", "2", "4"])
def test_numpy_path_is_their_code_through_scipy(name):
    case = CASES[name]
    S, D = np.array(case["src_m"]), np.array(case["dst_m"])
    centres, rhos, _, _ = gao.positions_numpy(S, D, 100, 0.6, 0.9)
    assert rhos.shape[0] == case["steps"]
    for j, ref in enumerate(case["first_steps"]):
        np.testing.assert_allclose(centres[j], ref["centre_m"], atol=1e-9)
        assert rhos[j] == pytest.approx(ref["rho_per_m"], rel=1e-9)
    was = _kernels.enabled()
    _kernels.set_enabled(False)
    try:
        m = _fit(case)
    finally:
        _kernels.set_enabled(was)
    np.testing.assert_array_equal(m.steps.rho, rhos)
    mapped = m.position(np.array(case["test_points_m"]))
    err_mm = np.linalg.norm(mapped - np.array(case["mapped_test_points_m"]), axis=1) * 1e3
    assert err_mm.max() < (0.05 if _numpy_exp_is_libm() else 0.5)


def test_lbfgsb_scalar_is_scipy_minimize():
    from scipy.optimize import minimize

    rng = np.random.default_rng(3)
    for _ in range(30):
        a, b, w = rng.uniform(0.2, 3.0), rng.uniform(-1, 1), rng.uniform(0.5, 5.0)
        hi = rng.uniform(1.0, 6.0)

        def f(x, a=a, b=b, w=w):
            return float(np.sin(w * x) * b + (x - a) ** 2 * 0.1)

        def fg(x, f=f, hi=hi):
            h = forward_step(x, 0.0, hi)
            return f(x), (f(x + h) - f(x)) / ((x + h) - x)

        ref = minimize(lambda z, f=f: f(float(z[0])), [hi / 10], bounds=[(0, hi)])
        assert lbfgsb_scalar(fg, hi / 10, 0.0, hi) == float(ref.x[0])


def test_gao_orientation_step_turns_small_differences_to_the_goal():
    S = np.array(CASES["exp1"]["src_m"])
    D = np.array(CASES["exp1"]["dst_m"])
    rng = np.random.default_rng(5)
    sq = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
    axis = rng.normal(size=(4, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = rng.uniform(0.2, 0.8, 4)  # below their angle function's pi/2 saturation
    dq = np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * axis], axis=1)
    m = mapping.fit("diff", S, D, src_wxyz=sq, dst_wxyz=dq, variant="gao")
    assert m.report.orientation_iterations == 100
    assert m.report.orientation_error_mean_rad < 0.05 * ang.mean()
    # their orientation step j is centred at a keypoint's position after position step j
    assert m.steps.o_rho[0] == 0.0 and not m.steps.o_rotvec[0].any()
    assert m.steps.o_rho[1:].min() >= 0.0 and m.steps.o_rho.max() <= 20.0
    again = mapping.from_dict(m.to_dict())
    np.testing.assert_allclose(again.orientation(S, sq), m.orientation(S, sq), atol=1e-12)


def test_their_angle_function_saturates_at_a_quarter_turn():
    q = np.array([1.0, 0.0, 0.0, 0.0])
    turned = np.array([[math.cos(a / 2), math.sin(a / 2), 0.0, 0.0] for a in (0.5, 1.5, 2.5)])
    d = gao.ori_dis(np.tile(q, (3, 1)), turned)
    assert d[0] == pytest.approx(0.5) and d[1] == pytest.approx(1.5)
    assert d[2] == pytest.approx(math.pi / 2, abs=1e-6)


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"variant": "gauss"}, "variant"),
        ({"beta": 0.0}, "beta"),
        ({"beta": 1.2}, "beta"),
        ({"beta": "x"}, "beta"),
        ({"rho_search": "bfgs"}, "rho_search"),
        ({"variant": "gao", "backtrack": True}, "backtrack"),
        ({"variant": "gao", "stop_on": "mean"}, "stop_on"),
        ({"variant": "gao", "rho_search": "grid"}, "rho_search"),
        ({"variant": "gao", "max_iterations": -1}, "max_iterations"),
    ],
)
def test_bad_options_name_the_field(options, field):
    case = CASES["exp1"]
    with pytest.raises(mapping.MappingError, match=f"^{field}: "):
        mapping.fit("diff", case["src_m"], case["dst_m"], **options)


def test_beta_and_lbfgsb_options_of_diff_and_rdiff():
    case = CASES["exp1_reverse"]
    S, D = case["src_m"], case["dst_m"]
    base = mapping.fit("diff", S, D)
    one = mapping.fit("diff", S, D, beta=1.0, rho_search="grid")
    np.testing.assert_array_equal(base.steps.rho, one.steps.rho)  # the defaults, unchanged
    m = mapping.fit("diff", S, D, beta=0.9, rho_search="lbfgsb", backtrack=False, max_iterations=5)
    g = _fit(case)
    # with beta 0.9 and L-BFGS-B the first step is theirs (the later ones differ: numpy's
    # vectorised cost vs their summation, and replica stops at tol_m)
    assert m.steps.rho[0] == pytest.approx(g.steps.rho[0], rel=1e-6)
    np.testing.assert_allclose(m.steps.vec[0], g.steps.vec[0], atol=1e-15)
    r = mapping.fit("rdiff", S, D, beta=0.5, rho_search="lbfgsb", max_iterations=10)
    assert r.report.details["beta"] == 0.5 and r.report.details["rho_search"] == "lbfgsb"
    assert r.report.error_mean_m < mapping.fit("rdiff", S, D, max_iterations=0).report.error_mean_m
