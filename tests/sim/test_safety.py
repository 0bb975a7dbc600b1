"""sim.safety on its own: the target check, the workspace box and reach, the blend weights and
the speed limiter, each against an independent computation or its stated rule."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.config import DOWN_WXYZ, Box, arm_at
from sim.errors import TargetError
from sim.poses import transform_point
from sim.safety import (
    FLANGE_BEHIND_TCP_M,
    SHOULDER_HEIGHT_M,
    SpeedLimiter,
    Workspace,
    arm_workspace,
    check_pose,
    smoothstep,
    smoothstep_rate,
)

DOWN = np.array(DOWN_WXYZ)
LO, HI = np.array([0.2, -0.2, 0.85]), np.array([1.0, 0.8, 1.45])
SHOULDER = np.array([0.6, 0.3, 1.15])


# -- check_pose ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("position", "wxyz", "message"),
    [
        ("abc", DOWN, "target: position and wxyz must be numbers"),
        ((0.5, 0.3, 1.0), ("w", 0, 0, 0), "target: position and wxyz must be numbers"),
        ((0.5, 0.3), DOWN, r"position: must have shape \(3,\), got \(2,\)"),
        ((0.5, 0.3, 1.0), (1.0, 0.0, 0.0), r"wxyz: must have shape \(4,\), got \(3,\)"),
        ((0.5, np.inf, 1.0), DOWN, r"position: must be finite, got \[0.5, inf, 1.0\]"),
        ((0.5, 0.3, 1.0), (np.nan, 1, 0, 0), r"wxyz: must be finite, got \[nan, 1.0, 0.0, 0.0\]"),
        (
            (0.5, 0.3, 1.0),
            (0.0, 1.002, 0.0, 0.0),
            "wxyz: must be a unit quaternion, its norm is 1.002",
        ),
        ((0.5, 0.3, 1.0), (0.0, 0.0, 0.0, 0.0), "wxyz: must be a unit quaternion, its norm is 0"),
    ],
)
def test_check_pose_names_the_field_and_the_problem(position, wxyz, message):
    with pytest.raises(TargetError, match=message):
        check_pose(position, wxyz)


def test_check_pose_normalises_within_its_tolerance_and_copies():
    p_in = np.array([0.5, 0.3, 1.0])
    for norm in (1.0 - 0.99e-3, 1.0 + 0.99e-3):
        q_in = np.array([0.0, norm, 0.0, 0.0])
        p, q = check_pose(p_in, q_in)
        np.testing.assert_array_equal(q, DOWN)
        np.testing.assert_array_equal(p, p_in)
        p[0] = 9.0
        assert p_in[0] == 0.5  # a copy: the caller's array is not the target
    for norm in (1.0 - 1.01e-3, 1.0 + 1.01e-3):
        with pytest.raises(TargetError, match="unit quaternion"):
            check_pose(p_in, (0.0, norm, 0.0, 0.0))


# -- Workspace -------------------------------------------------------------------------------


def test_flange_sits_behind_the_tcp_along_the_tool_axis():
    rng = np.random.default_rng(7)
    ws = Workspace(lo=LO, hi=HI, shoulder=SHOULDER, reach_m=0.85)
    p = np.array([0.5, 0.3, 1.0])
    for _ in range(20):
        wxyz = rng.normal(size=4)
        wxyz /= np.linalg.norm(wxyz)
        tool_z = Rotation.from_quat(wxyz, scalar_first=True).as_matrix()[:, 2]
        np.testing.assert_allclose(ws.flange(p, wxyz), p - FLANGE_BEHIND_TCP_M * tool_z, atol=1e-12)
    # Pointing down, the flange is straight above the tcp.
    np.testing.assert_allclose(
        ws.flange(p, DOWN), p + np.array([0, 0, FLANGE_BEHIND_TCP_M]), atol=1e-15
    )


def test_violation_allows_the_box_faces_and_names_each_crossing():
    ws = Workspace(lo=LO, hi=HI, shoulder=SHOULDER, reach_m=5.0)
    centre = (LO + HI) / 2
    assert ws.violation(centre, DOWN) is None
    for axis in range(3):
        for bound, step in ((LO, -1e-9), (HI, 1e-9)):
            p = centre.copy()
            p[axis] = bound[axis]
            assert ws.violation(p, DOWN) is None, (axis, "on the face")
            p[axis] = bound[axis] + step
            why = ws.violation(p, DOWN)
            assert why is not None and "is outside the workspace box" in why, (axis, step)
            assert f"{LO.tolist()}..{HI.tolist()} m" in why
    # The message gives the position to 0.1 mm.
    p = np.array([1.0012345, 0.3, 1.15])
    assert ws.violation(p, DOWN) == (
        f"position [1.0012, 0.3, 1.15] is outside the workspace box {LO.tolist()}..{HI.tolist()} m"
    )


def test_violation_holds_the_flange_to_the_reach_sphere():
    ws = Workspace(lo=LO, hi=HI, shoulder=SHOULDER, reach_m=0.3)
    # Pointing down the flange is 0.15 m above the tcp: put it 0.3 m from the shoulder in x.
    at_reach = SHOULDER + np.array([0.3 - 1e-9, 0.0, -FLANGE_BEHIND_TCP_M])
    assert ws.violation(at_reach, DOWN) is None
    beyond = np.array([0.9123456, 0.3, 1.0])  # flange (0.9123456, 0.3, 1.15): 0.312 m away
    assert ws.violation(beyond, DOWN) == (
        "position [0.9123, 0.3, 1.0] is out of reach (0.312 m > 0.3 m)"
    )


def test_a_flange_exactly_at_reach_is_allowed_and_left_alone():
    """The reach is a bound, not a margin: at exactly reach_m (in floats) the target stands."""
    ws = Workspace(lo=-np.ones(3), hi=np.ones(3), shoulder=np.zeros(3), reach_m=0.3)
    p = np.array([0.3, 0.0, -FLANGE_BEHIND_TCP_M])  # flange (0.3, 0, 0): d == 0.3 exactly
    assert np.linalg.norm(ws.flange(p, DOWN)) == 0.3
    assert ws.violation(p, DOWN) is None
    np.testing.assert_array_equal(ws.clamp(p, DOWN), p)


@pytest.mark.parametrize("side", ["lo", "hi"])
def test_clamp_keeps_the_box_after_pulling_back_to_the_reach(side):
    """A shoulder outside the box (beside its lo or hi face in x): pulling a target back onto
    the reach sphere moves it out through that face, and the last clip brings it back."""
    lo, hi = np.array([0.2, -1.0, 0.0]), np.array([0.6, 1.0, 2.0])
    x = 0.0 if side == "lo" else 0.8
    ws = Workspace(lo=lo, hi=hi, shoulder=np.array([x, 0.0, 1.0]), reach_m=0.5)
    face = 0.2 if side == "lo" else 0.6
    p = np.array([face, 0.9, 1.0 - FLANGE_BEHIND_TCP_M])  # on the face, beyond reach in y
    d = ws.flange(p, DOWN) - ws.shoulder
    sphere = ws.shoulder + d * (0.5 / np.linalg.norm(d)) + (p - ws.flange(p, DOWN))
    assert (sphere[0] < lo[0]) if side == "lo" else (sphere[0] > hi[0])  # the sphere leaves
    out = ws.clamp(p, DOWN)
    assert np.all(out >= lo) and np.all(out <= hi), out
    assert out[0] == face


def test_clamp_leaves_an_allowed_target_alone_and_lands_just_inside_the_reach():
    ws = Workspace(lo=LO, hi=HI, shoulder=SHOULDER, reach_m=0.3)
    inside = SHOULDER + np.array([0.1, 0.05, -FLANGE_BEHIND_TCP_M])
    np.testing.assert_array_equal(ws.clamp(inside, DOWN), inside)
    beyond = SHOULDER + np.array([0.35, 0.0, -FLANGE_BEHIND_TCP_M])
    out = ws.clamp(beyond, DOWN)
    # Pulled back along the shoulder -> flange line, onto (just inside) the sphere.
    np.testing.assert_allclose(
        out, SHOULDER + np.array([0.3, 0.0, -FLANGE_BEHIND_TCP_M]), atol=1e-9
    )
    assert np.linalg.norm(ws.flange(out, DOWN) - SHOULDER) <= 0.3
    assert ws.violation(out, DOWN) is None


# -- blend weights ---------------------------------------------------------------------------


def test_smoothstep_is_the_minimum_jerk_polynomial_clamped_to_0_1():
    for x, want in (
        (-1.0, 0.0),
        (0.0, 0.0),
        (0.25, 0.103515625),
        (0.5, 0.5),
        (1.0, 1.0),
        (1.01, 1.0),
        (1.5, 1.0),
        (2.0, 1.0),
    ):
        assert smoothstep(x) == pytest.approx(want, abs=1e-15), x
    ys = np.array([smoothstep(x) for x in np.linspace(-0.5, 2.5, 301)])
    assert np.all(np.diff(ys) >= 0) and ys.min() == 0.0 and ys.max() == 1.0


def test_smoothstep_rate_is_the_derivative_and_zero_outside():
    h = 1e-6
    for x in np.linspace(0.01, 0.99, 50):
        fd = (smoothstep(x + h) - smoothstep(x - h)) / (2 * h)
        assert smoothstep_rate(x) == pytest.approx(fd, rel=1e-6, abs=1e-9), x
    assert smoothstep_rate(0.5) == pytest.approx(1.875)
    for x in (-1.0, -0.01, 0.0, 1.0, 1.01, 1.5, 2.0):
        assert smoothstep_rate(x) == 0.0, x


# -- the speed limiter -----------------------------------------------------------------------


def test_limiter_passes_speeds_at_the_limit_and_scales_beyond_it():
    lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=2.0, release_s=0.5)
    assert lim.update({"a": 1.0}, {"a": 2.0}, 0.002) == (1.0, None)
    scale, why = lim.update({"a": 4.0}, {"a": 0.0}, 0.002)
    assert scale == 0.25 and why == "a tcp speed 4.000 m/s > 1.0 m/s"
    assert lim.scale == 0.25


def test_limiter_names_the_first_bound_that_binds_on_a_tie():
    lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=0.5, release_s=0.5)
    # a and b ask the same; then b's joints need exactly the same scale as the tcp bound.
    scale, why = lim.update({"a": 2.0, "b": 2.0}, {"a": 0.5, "b": 1.0}, 0.002)
    assert scale == 0.5 and why == "a tcp speed 2.000 m/s > 1.0 m/s"
    lim = SpeedLimiter(max_speed_mps=10.0, max_joint_speed_rps=0.5, release_s=0.5)
    scale, why = lim.update({}, {"a": 2.0, "b": 2.0}, 0.002)
    assert scale == 0.25 and why == "a joint speed 2.000 rad/s > 0.5 rad/s"


def test_limiter_takes_the_tightest_bound_over_every_arm_in_any_order():
    for tcp, named in (({"a": 4.0, "b": 2.0}, "a"), ({"a": 2.0, "b": 4.0}, "b")):
        lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=10.0, release_s=0.5)
        scale, why = lim.update(tcp, {}, 0.002)
        assert scale == 0.25 and why.startswith(f"{named} tcp speed 4.000"), tcp
    # A joint bound tighter than the tcp one wins and is named; a looser one does not.
    lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=0.5, release_s=0.5)
    scale, why = lim.update({"a": 2.0}, {"b": 4.0}, 0.002)
    assert scale == 0.125 and why == "b joint speed 4.000 rad/s > 0.5 rad/s"
    lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=0.5, release_s=0.5)
    scale, why = lim.update({"a": 4.0}, {"b": 1.5}, 0.002)
    assert scale == 0.25 and why.startswith("a tcp speed")


def test_limiter_releases_linearly_over_release_s_then_reports_nothing():
    lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=1.0, release_s=0.5)
    lim.update({"a": 2.0}, {}, 0.002)
    assert lim.scale == 0.5
    for k in range(1, 5):  # +0.1 per 0.05 s
        scale, why = lim.update({"a": 0.0}, {}, 0.05)
        assert scale == pytest.approx(0.5 + 0.1 * k) and why == "releasing after a limit"
    assert lim.update({"a": 0.0}, {}, 0.05) == (1.0, None)  # 0.5 + 0.5 (to within 1e-9)
    assert lim.scale == 1.0
    # While releasing, a limit looser than the ramp leaves the ramp; a tighter one takes over.
    lim.update({"a": 2.0}, {}, 0.002)
    scale, why = lim.update({"a": 1.6}, {}, 0.05)
    assert scale == pytest.approx(0.6) and why.startswith("a tcp speed 1.600")
    scale, why = lim.update({"a": 2.5}, {}, 0.05)
    assert scale == pytest.approx(0.4) and why.startswith("a tcp speed 2.500")


def test_limiter_reset_returns_to_full_speed():
    lim = SpeedLimiter(max_speed_mps=1.0, max_joint_speed_rps=1.0, release_s=10.0)
    assert lim.scale == 1.0  # a new limiter starts at full speed
    lim.update({"a": 5.0}, {}, 0.002)
    assert lim.scale == pytest.approx(0.2)
    lim.reset()
    assert lim.scale == 1.0
    assert lim.update({"a": 0.5}, {}, 0.002) == (1.0, None)


# -- an arm's workspace ----------------------------------------------------------------------


def _defaults(reach_m: float) -> SimpleNamespace:
    return SimpleNamespace(workspace_lo_m=tuple(LO), workspace_hi_m=tuple(HI), reach_m=reach_m)


def test_arm_workspace_takes_the_cells_values_where_it_gives_them():
    arm = arm_at("a", "follower", (0.0, 0.6, 0.0))
    ws = arm_workspace(arm, _defaults(reach_m=2.0))
    np.testing.assert_array_equal(ws.lo, LO)
    np.testing.assert_array_equal(ws.hi, HI)
    assert ws.reach_m == 0.85  # the UR5e's own reach, shorter than the default
    want = transform_point(arm.T_workspace_base, np.array([0.0, 0.0, 0.1625]))
    np.testing.assert_allclose(ws.shoulder, want, atol=1e-12)
    assert arm_workspace(arm, _defaults(reach_m=0.6)).reach_m == 0.6  # the tighter one

    own = replace(arm, box=Box((0.3, 0.0, 0.9), (0.9, 0.5, 1.3)), model="ur3e")
    ws = arm_workspace(own, _defaults(reach_m=2.0))
    np.testing.assert_array_equal(ws.lo, [0.3, 0.0, 0.9])
    np.testing.assert_array_equal(ws.hi, [0.9, 0.5, 1.3])
    assert ws.reach_m == 0.5
    want = transform_point(own.T_workspace_base, np.array([0.0, 0.0, 0.15185]))
    np.testing.assert_allclose(ws.shoulder, want, atol=1e-12)


def test_arm_workspace_of_a_user_model_takes_the_defaults(tmp_path):
    arm = arm_at("a", "follower", (0.0, 0.6, 0.0))
    (tmp_path / "mine.urdf").write_text("<robot name='mine'/>")
    user = replace(arm, model="mine", model_path=tmp_path / "mine.urdf", tcp_frame="tool")
    assert user.reach_m is None and user.shoulder_m == 0.0
    ws = arm_workspace(user, _defaults(reach_m=1.3))
    assert ws.reach_m == 1.3
    want = transform_point(user.T_workspace_base, np.array([0.0, 0.0, SHOULDER_HEIGHT_M]))
    np.testing.assert_allclose(ws.shoulder, want, atol=1e-12)
