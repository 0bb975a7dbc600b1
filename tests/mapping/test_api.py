"""The public surface: names, shapes, validation of every bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

import mapping
from mapping import MappingError

from .conftest import random_layout, random_quats

OWN = ("diff", "rdiff", "tadiff", "kabsch", "affine", "tps")


def test_every_public_name_imports():
    for name in mapping.__all__:
        assert getattr(mapping, name) is not None, name


def test_methods_listed():
    for m in (*OWN, "cdiff", "auto"):
        assert m in mapping.METHODS


def test_mapping_error_is_value_and_replica_error():
    assert issubclass(MappingError, ValueError)
    assert issubclass(MappingError, mapping.ReplicaError)


@pytest.fixture(scope="module")
def fitted():
    src, dst = random_layout(3, k=5)
    sq, dq = random_quats(3, k=5)
    return {m: mapping.fit(m, src, dst, src_wxyz=sq, dst_wxyz=dq) for m in OWN}


@pytest.mark.parametrize("method", OWN)
def test_shapes(fitted, method):
    m = fitted[method]
    p = np.array([0.3, 0.3, 0.3])
    P = np.full((7, 3), 0.3)
    q = np.array([1.0, 0, 0, 0])
    Q = np.tile(q, (7, 1))
    assert m.position(p).shape == (3,)
    assert m.position(P).shape == (7, 3)
    assert m.orientation(p, q).shape == (4,)
    assert m.orientation(P, Q).shape == (7, 4)
    assert m.jacobian(p).shape == (3, 3)
    assert m.jacobian(P).shape == (7, 3, 3)
    assert m.velocity(p, p).shape == (3,)
    assert m.velocity(P, P).shape == (7, 3)
    pos, ori = m.pose(p, q)
    assert pos.shape == (3,) and ori.shape == (4,)
    np.testing.assert_allclose(pos, m.position(p), atol=1e-15)
    np.testing.assert_allclose(ori, m.orientation(p, q), atol=1e-15)
    assert m.method == method
    assert m.src.shape == m.dst.shape == (5, 3)
    r = m.report
    assert r.method == method
    assert len(r.errors_m) == 5
    assert r.error_max_m == pytest.approx(max(r.errors_m))
    assert r.fit_s >= 0
    json.dumps(m.to_dict())


@pytest.mark.parametrize("method", OWN)
def test_velocity_is_jacobian_times_v(fitted, method):
    m = fitted[method]
    p = np.array([0.25, 0.35, 0.4])
    v = np.array([0.1, -0.2, 0.05])
    np.testing.assert_allclose(m.velocity(p, v), m.jacobian(p) @ v, atol=1e-14)


GOOD = np.array([[0.1, 0.1, 0.1], [0.4, 0.1, 0.2], [0.2, 0.5, 0.1], [0.3, 0.3, 0.5]])


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"method": "nope"}, "method"),
        ({"method": 3}, "method"),
        ({"src": GOOD[:, :2]}, "src"),
        ({"src": GOOD.ravel()}, "src"),
        ({"dst": np.vstack([GOOD, GOOD[:1] + 0.3])}, "dst"),
        ({"src": np.where(GOOD == 0.5, np.nan, GOOD)}, "src"),
        ({"dst": np.where(GOOD == 0.5, np.inf, GOOD)}, "dst"),
        ({"src": np.vstack([GOOD[:3], GOOD[:1]])}, "src"),
        ({"dst": np.vstack([GOOD[:3], GOOD[1:2]])}, "dst"),
        ({"src": "abc"}, "src"),
        ({"src": None}, "src"),
        ({"src_wxyz": np.tile([1.0, 0, 0, 0], (4, 1))}, "dst_wxyz"),
        ({"src_wxyz": np.zeros((4, 4)), "dst_wxyz": np.tile([1.0, 0, 0, 0], (4, 1))}, "src_wxyz"),
        (
            {
                "src_wxyz": np.tile([1.0, 0, 0, 0], (3, 1)),
                "dst_wxyz": np.tile([1.0, 0, 0, 0], (4, 1)),
            },
            "src_wxyz",
        ),
        (
            {"src_wxyz": np.tile([1.0, 0, 0], (4, 1)), "dst_wxyz": np.tile([1.0, 0, 0, 0], (4, 1))},
            "src_wxyz",
        ),
        (
            {"dst_wxyz": np.full((4, 4), np.nan), "src_wxyz": np.tile([1.0, 0, 0, 0], (4, 1))},
            "dst_wxyz",
        ),
        ({"bogus": 1}, "bogus"),
        ({"tol_m": -1}, "tol_m"),
        ({"tol_m": float("nan")}, "tol_m"),
        ({"max_iterations": 2.5}, "max_iterations"),
        ({"max_iterations": -1}, "max_iterations"),
        ({"mu": 1.0}, "mu"),
        ({"mu": 0}, "mu"),
        ({"tol_rad": 0}, "tol_rad"),
        ({"backtrack": "yes"}, "backtrack"),
    ],
)
def test_bad_input_raises_mapping_error_naming_it(kwargs, word):
    args = {"method": "diff", "src": GOOD, "dst": GOOD[::-1] + 0.05}
    args.update(kwargs)
    method = args.pop("method")
    src = args.pop("src")
    dst = args.pop("dst")
    with pytest.raises(MappingError, match=word):
        mapping.fit(method, src, dst, **args)


@pytest.mark.parametrize(
    ("method", "kwargs", "word"),
    [
        ("rdiff", {"center": "moon"}, "center"),
        ("tadiff", {"twist": "wrong"}, "twist"),
        ("tadiff", {"rho_sig": 0}, "rho_sig"),
        ("tadiff", {"reflections": 1}, "reflections"),
        ("kabsch", {"tol_m": 0.01}, "tol_m"),
        ("diff", {"center": "centroid"}, "center"),
    ],
)
def test_method_options_validated(method, kwargs, word):
    with pytest.raises(MappingError, match=word):
        mapping.fit(method, GOOD, GOOD[::-1] + 0.05, **kwargs)


@pytest.mark.parametrize(("method", "k"), [("rdiff", 1), ("tadiff", 2), ("kabsch", 2), ("tps", 3)])
def test_too_few_keypoints(method, k):
    with pytest.raises(MappingError, match="at least"):
        mapping.fit(method, GOOD[:k], GOOD[:k] + 0.05)


def test_tps_coplanar_is_an_error_not_nan():
    flat = GOOD.copy()
    flat[:, 2] = 0.2
    with pytest.raises(MappingError, match="coplanar"):
        mapping.fit("tps", flat, GOOD)


def test_evaluation_inputs_validated(fitted):
    m = fitted["diff"]
    for bad in ([0.1, 0.2], [[0.1, 0.2, np.nan]], "x", np.zeros((2, 2))):
        with pytest.raises(MappingError, match="p"):
            m.position(bad)
        with pytest.raises(MappingError, match="p"):
            m.jacobian(bad)
    with pytest.raises(MappingError, match="wxyz"):
        m.orientation([0.1, 0.2, 0.3], [0.0, 0, 0, 0])
    with pytest.raises(MappingError, match="wxyz"):
        m.orientation([0.1, 0.2, 0.3], np.tile([1.0, 0, 0, 0], (2, 1)))
    with pytest.raises(MappingError, match="v"):
        m.velocity([0.1, 0.2, 0.3], np.zeros((2, 3)))
    with pytest.raises(MappingError, match="p_hat"):
        m.inverse_position([np.inf, 0, 0])


def test_from_dict_rejects_malformed(fitted):
    d = fitted["diff"].to_dict()
    with pytest.raises(MappingError, match="format"):
        mapping.from_dict({**d, "format": "x"})
    with pytest.raises(MappingError, match="version"):
        mapping.from_dict({**d, "version": 99})
    with pytest.raises(MappingError, match="kind"):
        mapping.from_dict({**d, "kind": "martian"})
    with pytest.raises(MappingError):
        mapping.from_dict({**d, "params": {"steps": {"kind": [0]}}})
    with pytest.raises(MappingError, match="d"):
        mapping.from_dict([1, 2])


def test_quality_inputs_validated(fitted):
    m = fitted["diff"]
    with pytest.raises(MappingError, match="spacing"):
        mapping.quality(m, 0.1, 0.6, spacing=0)
    with pytest.raises(MappingError, match="hi"):
        mapping.quality(m, 0.6, 0.1)
    with pytest.raises(MappingError, match="lo"):
        mapping.quality(m, [np.nan, 0, 0], 0.6)
    with pytest.raises(MappingError, match="spacing"):
        mapping.quality(m, 0.0, 10.0, spacing=1e-3)
    with pytest.raises(MappingError, match="map"):
        mapping.quality("not a map", 0.1, 0.6)


def test_fit_does_not_modify_inputs():
    src, dst = random_layout(11)
    s0, d0 = src.copy(), dst.copy()
    m = mapping.fit("diff", src, dst)
    np.testing.assert_array_equal(src, s0)
    np.testing.assert_array_equal(dst, d0)
    with pytest.raises(ValueError):
        m.src[0, 0] = 1.0
