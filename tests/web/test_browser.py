"""The operator UI in Debian's chromium, against the real stack (see conftest.py).

Screenshots land in artifacts/screenshots/ (git-ignored).
"""

from __future__ import annotations

import contextlib
import threading

import numpy as np
import pytest

from mapping.errors import ReplicaError
from tests.web.conftest import DOWN_WXYZ, screenshot, wait_for
from tests.web.gizmo import drag_along_axis

pytestmark = pytest.mark.browser


def _client(stack, page):
    return stack.ui.server.get_clients()[page.client_id]


def _gizmo_ready(stack, page):
    """The tab's gizmo, once it sits on the operator's target."""
    gizmo = wait_for(lambda: stack.ui.gizmo(page.client_id), 10, "the gizmo")
    wait_for(
        lambda: np.allclose(gizmo.position, stack.operator_target(), atol=1e-6), 10, "gizmo sync"
    )
    return gizmo


def _take_control_and_engage(stack, page):
    page.get_by_role("button", name="Take control", exact=True).click()
    wait_for(lambda: stack.ui.control.may_command(page.client_id), 10, "control")
    engage = page.get_by_role("button", name="Engage", exact=True)
    wait_for(lambda: engage.is_enabled(), 10, "Engage to be enabled")
    engage.click()
    try:
        wait_for(lambda: stack.snapshot().engaged, 10, "the loop to engage")
    except AssertionError as exc:  # a fault (a refusal shows as a notification in the tab)
        shown = page.locator("body").inner_text()[-1500:]
        raise AssertionError(f"{exc}; fault {stack.snapshot().fault!r}; page: {shown}") from exc
    # The engage blend (1 s) moves every target from where its arm stood to the live one.
    wait_for(
        lambda: stack.snapshot().loop_time_s > 0 and _blend_done(stack), 10, "the engage blend"
    )


def _blend_done(stack) -> bool:
    snap = stack.snapshot()
    follower = snap.robots["right_arm"]
    target = stack.operator_target()
    if target is None or not np.all(np.isfinite(follower.target_position)):
        return False
    mapped = stack.follower_map().position(target)
    return bool(np.linalg.norm(follower.target_position - mapped) < 1e-3)


def _follower_at_mapped_target(stack, tol_m=1e-3):
    target = stack.operator_target()
    mapped = stack.follower_map().position(target)
    actual = np.asarray(stack.snapshot().robots["right_arm"].target_position)
    return np.linalg.norm(actual - mapped) < tol_m


def test_page_loads_and_shows_the_cell(clear, tabs):
    page = tabs[0]
    for label in ("E-STOP", "Take control", "Engage", "Reset", "Open gripper"):
        assert page.get_by_role("button", name=label, exact=True).is_visible()
    page.get_by_text("Loop rate").first.wait_for(state="visible")

    # The scene: the arms' grey meshes and the keypoints' colours on screen.
    def cell_drawn() -> bool:
        shot = np.asarray(_png(page.screenshot()))
        scene = shot[:, :680, :3].astype(int)  # left of the control panel
        grey = np.all(np.abs(scene - scene.mean(axis=-1, keepdims=True)) < 6, axis=-1)
        arm = grey & (scene.mean(axis=-1) > 90) & (scene.mean(axis=-1) < 235)
        red = (scene[..., 0] > 150) & (scene[..., 1] < 90) & (scene[..., 2] < 90)
        return arm.sum() > 2000 and red.sum() > 30

    wait_for(cell_drawn, 60, "the cell to be drawn", poll_s=1.0)
    screenshot(page, "01_cell")


def _png(data: bytes):
    import io

    from matplotlib.image import imread

    return (imread(io.BytesIO(data), format="png") * 255).astype(np.uint8)


def test_dragging_the_gizmo_moves_the_follower_target_to_the_mapped_pose(clear, tabs):
    stack, page = clear, tabs[0]
    gizmo = _gizmo_ready(stack, page)
    _take_control_and_engage(stack, page)
    before = stack.operator_target().copy()
    direction = drag_along_axis(page, _client(stack, page), gizmo, axis=0, distance_m=0.08)
    wait_for(
        lambda: np.linalg.norm(stack.operator_target() - before) > 0.02,
        10,
        "the primary target to move",
    )
    page.wait_for_timeout(300)  # the drag's last updates
    step = stack.operator_target() - before
    # The drag moved the target along the dragged axis (the primary workspace is the world).
    assert np.dot(step, direction) > 0.8 * np.linalg.norm(step)
    wait_for(lambda: _follower_at_mapped_target(stack), 10, "the follower target")
    wait_for(lambda: stack.snapshot().robots["right_arm"].tracking_error_m < 0.01, 20, "tracking")
    screenshot(page, "02_gizmo_drag")
    # A gizmo held still sends nothing, yet the loop's watchdog (0.2 s) stays quiet: the UI
    # keeps the controlling tab's target alive ...
    page.wait_for_timeout(1000)
    assert stack.snapshot().engaged and stack.snapshot().fault is None
    # ... until that tab gives up control: then the watchdog stops the arms.
    page.get_by_role("button", name="Release control", exact=True).click()
    wait_for(lambda: (stack.snapshot().fault or "").startswith("watchdog"), 10, "the watchdog")


def test_switching_the_method_changes_follower_target_and_report(clear, tabs):
    stack, page = clear, tabs[0]
    _gizmo_ready(stack, page)
    _take_control_and_engage(stack, page)
    # Away from the keypoints, where the methods differ most.
    page.get_by_role("button", name="+x", exact=True).click()
    page.get_by_role("button", name="+z", exact=True).click()
    wait_for(lambda: _follower_at_mapped_target(stack), 10, "the follower target")
    old_id = stack.services.teleop.assignments()["right_arm"]
    old_method = stack.services.maps.get(old_id).method
    new_label, new_method = ("DIFF", "diff") if old_method != "diff" else ("R-DIFF", "rdiff")
    old_target = stack.snapshot().robots["right_arm"].target_position.copy()

    page.get_by_role("combobox", name="Method").click()
    page.get_by_role("option", name=new_label, exact=True).click()
    wait_for(lambda: stack.services.teleop.assignments()["right_arm"] != old_id, 60, "the new map")
    new_id = stack.services.teleop.assignments()["right_arm"]
    assert stack.services.maps.get(new_id).method == new_method
    # The loop blends to the new map, then the follower target is the new map's image.
    wait_for(lambda: _follower_at_mapped_target(stack), 15, "the blended switch")
    new_target = stack.snapshot().robots["right_arm"].target_position
    assert np.linalg.norm(new_target - old_target) > 1e-3
    page.get_by_text(f"Method: {new_label}").wait_for(state="visible", timeout=20_000)
    page.get_by_text("Keypoint error").first.wait_for(state="visible")
    page.get_by_text("Max gradient").first.wait_for(state="visible")
    screenshot(page, "03_method_switch")


def test_estop_stops_the_twin_from_any_tab(clear, tabs):
    stack, (driver, watcher) = clear, tabs
    _gizmo_ready(stack, driver)
    _take_control_and_engage(stack, driver)
    # A long move (the speed limiter makes it take seconds), streamed the way a REST frontend
    # streams it (one target alone would let the 0.2 s watchdog stop the arms first), so the
    # arms still move when the e-stop lands.
    streaming = threading.Event()

    def stream() -> None:
        while not streaming.wait(0.02):
            with contextlib.suppress(ReplicaError):  # refused once the e-stop latched
                stack.services.teleop.set_primary_target([0.6, -0.15, 1.15], list(DOWN_WXYZ))

    frontend = threading.Thread(target=stream, name="test-frontend", daemon=True)
    frontend.start()
    try:
        speed = lambda: stack.snapshot().robots["left_arm"].speed_mps  # noqa: E731
        wait_for(lambda: speed() > 0.02, 10, "the arm to move")
        # The watching tab holds no control, yet its e-stop works.
        assert not stack.ui.control.may_command(watcher.client_id)
        before = stack.snapshot()
        assert before.engaged and before.fault is None, before.fault  # still driven
        watcher.get_by_role("button", name="E-STOP", exact=True).click()
        wait_for(lambda: stack.snapshot().estop, 5, "the e-stop")
    finally:
        streaming.set()
        frontend.join(5)

    # The twin runs in the controller process: its measured state comes with the snapshot.
    def still() -> bool:
        return all(stack.snapshot().robots[r].speed_mps < 1e-3 for r in ("left_arm", "right_arm"))

    wait_for(still, 5, "the twin to stop")
    q0 = np.array(stack.snapshot().robots["left_arm"].joint_positions)
    watcher.wait_for_timeout(500)
    np.testing.assert_allclose(stack.snapshot().robots["left_arm"].joint_positions, q0, atol=1e-4)
    assert not stack.snapshot().engaged
    engage = driver.get_by_role("button", name="Engage", exact=True)
    wait_for(lambda: engage.is_disabled(), 10, "Engage to be disabled")
    screenshot(watcher, "04_estop")
    driver.get_by_role("button", name="Reset", exact=True).click()
    wait_for(lambda: not stack.snapshot().estop, 10, "the reset")


def test_a_second_tab_cannot_move_the_target_without_taking_control(clear, tabs):
    stack, (first, second) = clear, tabs
    _gizmo_ready(stack, first)
    gizmo2 = _gizmo_ready(stack, second)
    first.get_by_role("button", name="Take control", exact=True).click()
    wait_for(lambda: stack.ui.control.may_command(first.client_id), 10, "control")
    before = stack.operator_target().copy()

    # The watching tab: no driving controls, and its gizmo does not move the target.
    assert second.get_by_role("button", name="Engage", exact=True).is_disabled()
    assert not second.get_by_role("button", name="+x", exact=True).is_visible()
    second.get_by_text("Watching").first.wait_for(state="visible")
    drag_along_axis(second, _client(stack, second), gizmo2, axis=0, distance_m=0.08)
    second.wait_for_timeout(1000)
    np.testing.assert_allclose(stack.operator_target(), before, atol=1e-9)
    screenshot(second, "05_watcher_refused")

    second.get_by_role("button", name="Take control", exact=True).click()
    wait_for(lambda: stack.ui.control.may_command(second.client_id), 10, "control to move")
    first.get_by_text("Watching").first.wait_for(state="visible")
    wait_for(lambda: not gizmo2.disable_axes, 10, "the gizmo to unlock")
    # The unlock reaches the browser a moment later; a drag before that orbits the view.
    for _attempt in range(3):
        second.wait_for_timeout(1000)
        drag_along_axis(second, _client(stack, second), gizmo2, axis=0, distance_m=0.08)
        second.wait_for_timeout(500)
        if np.linalg.norm(stack.operator_target() - before) > 0.02:
            break
    assert np.linalg.norm(stack.operator_target() - before) > 0.02, "the holder's drag failed"
    screenshot(second, "06_after_take_control")


def test_the_lattice_toggle_draws_the_warped_grid_for_a_watching_tab(clear, tabs):
    stack, page = clear, tabs[1]
    assert not stack.ui.control.may_command(page.client_id)  # a view toggle needs no control
    box = page.get_by_role("checkbox", name="Warped lattice")
    box.check()
    wait_for(lambda: stack.ui.lattice_shown(page.client_id, "right_arm"), 20, "the lattice")
    lattice = stack.ui.lattice("right_arm")
    mapped = stack.follower_map().position(np.array([0.2, -0.2, 0.85]))
    # The lattice's first corner is the image of the box's corner, in the follower frame.
    assert np.min(np.linalg.norm(lattice.segments.reshape(-1, 3) - mapped, axis=1)) < 1e-9
    assert lattice.max_gradient > 1.0
    page.wait_for_timeout(1500)
    screenshot(page, "07_lattice")
    box.uncheck()
    wait_for(lambda: not stack.ui.lattice_shown(page.client_id, "right_arm"), 10, "no lattice")
