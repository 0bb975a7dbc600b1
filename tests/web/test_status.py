import math
from types import SimpleNamespace

import numpy as np
import pytest

from web.config import UIConfig
from web.control import ControlState
from web.errors import UIConfigError
from web.ports import ActiveMap
from web.status import control_markdown, loop_state, report_markdown, status_markdown


def robot(**kw):
    base = dict(
        role="follower",
        map_id=3,
        target_position=np.zeros(3),
        target_wxyz=np.array([1.0, 0, 0, 0]),
        actual_position=np.zeros(3),
        actual_wxyz=np.array([1.0, 0, 0, 0]),
        joint_positions=np.zeros(6),
        speed_mps=0.12,
        limited=False,
        tracking_error_m=0.0042,
        fault=None,
    )
    base.update(kw)
    return SimpleNamespace(**base)


def snapshot(**kw):
    base = dict(
        engaged=True,
        estop=False,
        fault=None,
        rate_hz=499.7,
        tick_p99_ms=0.61,
        deadline_misses=3,
        stamp_s=0.0,
        seq=1,
        robots={"left_arm": robot(role="primary"), "right_arm": robot(limited=True)},
    )
    base.update(kw)
    return SimpleNamespace(**base)


def test_status_panel_shows_rate_misses_fault_limiter_and_tracking():
    text = status_markdown(snapshot(fault="watchdog: no primary target for 0.25 s"))
    assert "499.7 Hz" in text and "0.61 ms" in text and "**Deadline misses:** 3" in text
    assert "watchdog: no primary target" in text
    assert "| right_arm | 4.2 mm | 0.120 m/s | **LIMITING** |" in text
    assert "| left_arm | 4.2 mm | 0.120 m/s | off |" in text


def test_loop_state_word():
    assert loop_state(snapshot()) == "ENGAGED"
    assert loop_state(snapshot(engaged=False)) == "disengaged"
    assert loop_state(snapshot(fault="backend: gone")) == "FAULT"
    assert loop_state(snapshot(estop=True, fault="e-stop")) == "E-STOP"


def test_unknown_numbers_show_as_dashes():
    text = status_markdown(snapshot(robots={"a": robot(tracking_error_m=math.nan)}))
    assert "| a | – |" in text


def test_control_banner_per_tab():
    assert "You hold control" in control_markdown(ControlState(2, (1, 2)), 2)
    assert "Tab 2 holds control" in control_markdown(ControlState(2, (1, 2)), 1)
    assert "Nobody holds control" in control_markdown(ControlState(None, (1,)), 1)


def test_fit_report_reads_objects_and_json_mappings():
    from_json = ActiveMap(
        follower="right_arm",
        method="rdiff",
        map=None,
        map_id=7,
        report={"error_mean_m": 0.001, "error_max_m": 0.002, "iterations": 12, "fit_s": 0.5},
        quality={"max_gradient": 2.9, "min_det": 0.16, "folds": False},
    )
    text = report_markdown(from_json)
    for part in ("R-DIFF", "map 7", "mean 1.0 mm", "max 2.0 mm", "12", "0.500 s", "2.9", "0.16"):
        assert part in text
    as_object = ActiveMap(
        "right_arm", "diff", None, report=SimpleNamespace(error_mean_m=0.01, converged=False)
    )
    text = report_markdown(as_object)
    assert "mean 10.0 mm" in text and "NOT converged" in text
    assert "No map" in report_markdown(None)
    folded = ActiveMap("f", "diff", None, quality={"max_gradient": 9, "min_det": -1, "folds": 1})
    assert "FOLDS" in report_markdown(folded)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"port": 70000}, "port"),
        ({"pose_rate_hz": 0}, "pose_rate_hz"),
        ({"lattice_spacing_m": float("nan")}, "lattice_spacing_m"),
        ({"gradient_cap": 1.0}, "gradient_cap"),
        ({"lattice_subdivisions": 0}, "lattice_subdivisions"),
        ({"mesh_max_faces": 3}, "mesh_max_faces"),
        ({"workspace_lo_m": (1, 0, 0), "workspace_hi_m": (0, 1, 1)}, "workspace_lo_m"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(UIConfigError, match=field):
        UIConfig(**kwargs)


def test_keypoints_take_the_paper_colours_by_name():
    from web.ui import KEYPOINT_COLOURS, keypoint_colour

    assert keypoint_colour("red", 3) == KEYPOINT_COLOURS["red"]
    assert keypoint_colour("Yellow_block", 0) == KEYPOINT_COLOURS["yellow"]
    # Unnamed colours cycle through the paper's four in order.
    assert [keypoint_colour(f"k{i}", i) for i in range(5)] == [
        *KEYPOINT_COLOURS.values(),
        KEYPOINT_COLOURS["red"],
    ]
