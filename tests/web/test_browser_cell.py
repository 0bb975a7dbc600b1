"""The operator UI of the three-arm example cell (sim/cells/three_arms.toml) in Debian's
chromium: every arm drawn, one follower panel per follower, both followers tracking the
primary through their own maps."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from tests.web.conftest import DOWN_WXYZ, open_tab, running_stack, screenshot, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

CELL = Path(__file__).resolve().parents[2] / "sim" / "cells" / "three_arms.toml"
FOLLOWERS = ("ur3e_side", "ur5e_far")
START_M = (0.6, 0.3, 1.15)


@pytest.fixture(scope="module")
def three(tmp_path_factory: pytest.TempPathFactory):
    with running_stack(tmp_path_factory.mktemp("replica-three"), cell=CELL) as stack:
        yield stack


@pytest.fixture(scope="module")
def tab(browser, three):
    contexts: list = []
    try:
        yield open_tab(browser, three, contexts)
    finally:
        for context in contexts:
            context.close()


def _mapped(stack, follower: str, p: np.ndarray) -> np.ndarray:
    map_id = stack.services.teleop.assignments()[follower]
    return np.asarray(stack.services.maps.get_map(map_id).position(p), dtype=float)


def _tracking(stack, target: np.ndarray, tol_m: float) -> bool:
    snap = stack.snapshot()
    for name in FOLLOWERS:
        robot = snap.robots[name]
        if robot.actual_position is None:
            return False
        if np.linalg.norm(np.asarray(robot.actual_position) - _mapped(stack, name, target)) > tol_m:
            return False
    primary = snap.robots["primary"]
    return bool(np.linalg.norm(np.asarray(primary.actual_position) - target) < tol_m)


def test_three_arms_drawn_two_follower_panels_both_follow(three, tab):
    stack, page = three, tab
    # Three arms' meshes keep a software-rendered browser busy for long stretches on a shared
    # machine (a 30 s click timeout was seen during the full suite): wait longer.
    page.set_default_timeout(120_000)
    ui = stack.ui
    # Every arm of the cell is drawn: visual geoms of each arm's links in the UI's meshes.
    model = ui._model
    drawn = {
        (
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[g.geom_id]) or ""
        ).split("/", 1)[0]
        for g in ui._meshes.geoms
    }
    assert {"primary", *FOLLOWERS} <= drawn
    # One follower panel per follower, each with its own method pick and lattice.
    for name in FOLLOWERS:
        page.get_by_text(f"Follower {name}", exact=True).wait_for(state="visible")
    assert page.get_by_text("Warped lattice", exact=True).count() == 2
    assert page.get_by_text("Method", exact=True).count() == 2

    stack.services.teleop.set_primary_target(list(START_M), list(DOWN_WXYZ))
    page.get_by_role("button", name="Take control", exact=True).click()
    wait_for(lambda: ui.control.may_command(page.client_id), 10, "control")
    engage = page.get_by_role("button", name="Engage", exact=True)
    wait_for(lambda: engage.is_enabled(), 10, "Engage to be enabled")
    engage.click()
    wait_for(lambda: stack.snapshot().engaged, 10, "the loop to engage")
    # Nudge the primary from the UI; both followers settle on their maps' images of it.
    for label in ("+x", "+y", "-z"):
        page.get_by_role("button", name=label, exact=True).click()
    page.wait_for_timeout(300)
    target = stack.operator_target()
    assert np.linalg.norm(target - np.array(START_M)) > 0.01
    wait_for(lambda: _tracking(stack, stack.operator_target(), 0.005), 60, "both followers")
    errors = {
        n: float(
            np.linalg.norm(
                stack.snapshot().robots[n].actual_position
                - _mapped(stack, n, stack.operator_target())
            )
        )
        for n in FOLLOWERS
    }
    assert all(e <= 0.005 for e in errors.values()), errors
    screenshot(page, "10_three_arms")
    page.get_by_role("button", name="Release control", exact=True).click()
