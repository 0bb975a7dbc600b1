"""The UI behind the login, in Debian's chromium against the real stack (see conftest.py):
nothing without a session, an observer watches and stops, an operator drives, logout ends it."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import viser
import websockets
from websockets.sync.client import connect

from tests.web.conftest import screenshot, wait_for

pytestmark = pytest.mark.browser
PASSWORD = "correct horse battery"
SUBPROTOCOL = f"viser-v{viser.__version__}"


def _account(stack, name: str, role: str) -> None:
    accounts = stack.app.state.security.accounts
    try:
        accounts.get(name)
    except LookupError:
        accounts.add(name, role, PASSWORD)


def _login(browser, stack, name: str):
    """Log in through the login page as a person would; returns (context, page, client id)."""
    before = set(stack.ui.server.get_clients())
    context = browser.new_context(viewport={"width": 1100, "height": 720})
    page = context.new_page()
    page.set_default_timeout(30_000)
    page.goto(f"{stack.base_url}/ui/", timeout=60_000)
    assert page.url == f"{stack.base_url}/ui/login"
    page.get_by_label("Name").fill(name)
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Log in").click()
    page.get_by_role("button", name="E-STOP", exact=True).wait_for(state="visible", timeout=60_000)
    new = wait_for(lambda: set(stack.ui.server.get_clients()) - before, 30, "the tab")
    cid = next(iter(new))
    # The scene's meshes keep a software-rendered browser busy for seconds after it loads.
    client = stack.ui.server.get_clients()[cid]
    wait_for(lambda: client.camera.image_width > 0, 60, "the tab to report its camera")
    page.set_default_timeout(60_000)
    return context, page, cid


def _audit(stack) -> list[tuple[str, str, str]]:
    entries, _ = stack.app.state.security.audit.page(0, 1000)
    return [(e.account, e.action, e.outcome) for e in entries]


def _socket(url: str, **kwargs):
    # The sync client: Playwright's sync API already runs an event loop in this thread.
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, **kwargs) as ws:
        return ws.recv(timeout=10)


def test_without_login_only_the_login_page_and_no_socket(browser, stack):
    before = set(stack.ui.server.get_clients())
    context = browser.new_context()
    try:
        page = context.new_page()
        page.goto(f"{stack.base_url}/ui/", timeout=60_000)
        assert page.url == f"{stack.base_url}/ui/login"
        page.get_by_role("button", name="Log in").wait_for(state="visible")
        assert page.get_by_role("button", name="E-STOP").count() == 0
        assert page.locator("canvas").count() == 0
        screenshot(page, "login_page")
    finally:
        context.close()
    with httpx.Client(base_url=stack.base_url) as c:
        assert c.get("/ui/").status_code == 303
        assert c.get("/ui/assets/index.js").status_code == 401
        forged = {"Cookie": "replica_session=forged-session-id-0123456789"}
        assert c.get("/ui/", headers=forged).status_code == 303
    ws_url = stack.base_url.replace("http://", "ws://") + "/ui"
    for headers in ({}, {"Cookie": "replica_session=forged-session-id-0123456789"}):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            _socket(ws_url, origin=stack.base_url, additional_headers=headers)
        assert refused.value.response.status_code == 403
    # Viser itself listens on loopback only, and a tab that skips the proxy (no ticket) is
    # closed as soon as it introduces itself, before it gets any control.
    assert stack.ui.config.host == "127.0.0.1"
    context = browser.new_context()
    try:
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{stack.ui.port}/", timeout=60_000)
        page.wait_for_timeout(5_000)
        assert page.get_by_role("button", name="E-STOP").count() == 0
        assert page.get_by_role("button", name="Take control").count() == 0
        # Viser's page reconnects after each close, so a fresh connection may be in flight at
        # any instant: none may survive 1.5 s.
        extra = set(stack.ui.server.get_clients()) - before
        page.wait_for_timeout(1_500)
        assert not extra & set(stack.ui.server.get_clients()), extra
    finally:
        context.close()


def test_an_observer_sees_the_cell_and_may_estop_but_cannot_take_control(clear, browser, stack):
    _account(stack, "oscar", "observer")
    context, page, cid = _login(browser, stack, "oscar")
    try:
        page.get_by_text("oscar (observer)").wait_for(state="visible")
        assert page.locator("canvas").count() >= 1  # the cell's 3D view
        for name in ("Take control", "Engage", "Reset", "Open gripper"):
            assert page.get_by_role("button", name=name, exact=True).count() == 0, name
        screenshot(page, "observer")
        page.get_by_role("button", name="E-STOP", exact=True).click()
        wait_for(lambda: stack.snapshot().estop, 10, "the e-stop")
        # The server refuses an observer's take (a crafted message would land here too).
        stack.ui.commands.take(cid)
        assert not stack.ui.control.may_command(cid)
        r = context.request.post(
            f"{stack.base_url}/api/v1/teleop/engage", headers={"Origin": stack.base_url}
        )
        assert r.status == 403
        stack.app.state.security.audit.flush()
        audit = _audit(stack)
        assert ("oscar", "estop", "ok") in audit
        assert ("oscar", "take_control", "denied") in audit
    finally:
        context.close()


def test_an_operator_drives_and_logout_ends_the_session(clear, browser, stack):
    _account(stack, "olivia", "operator")
    context, page, cid = _login(browser, stack, "olivia")
    try:
        page.get_by_text("olivia (operator)").wait_for(state="visible")
        page.get_by_role("button", name="Take control", exact=True).click()
        wait_for(lambda: stack.ui.control.may_command(cid), 10, "control")
        page.get_by_text("control: olivia (you)").wait_for(state="visible")
        engage = page.get_by_role("button", name="Engage", exact=True)
        wait_for(lambda: engage.is_enabled(), 10, "Engage to be enabled")
        engage.click()
        wait_for(lambda: stack.snapshot().engaged, 10, "the loop to engage")
        wait_for(lambda: stack.operator_target() is not None, 10, "a target")
        start = stack.operator_target()
        page.get_by_role("button", name="+z", exact=True).click()
        try:
            wait_for(lambda: stack.operator_target()[2] > start[2] + 1e-4, 10, "the nudge")
        except AssertionError as exc:  # what the tab showed (a refusal is a notification)
            shown = page.locator("body").inner_text()[-1500:]
            raise AssertionError(f"{exc}; target {stack.operator_target()}; page: {shown}") from exc
        assert np.allclose(stack.operator_target()[:2], start[:2], atol=1e-6)
        close = page.get_by_role("button", name="Close gripper", exact=True)
        wait_for(lambda: close.is_enabled(), 10, "the gripper button")
        close.click()
        page.get_by_role("button", name="Release control", exact=True).click()
        wait_for(lambda: not stack.ui.control.may_command(cid), 10, "control released")
        stack.app.state.security.audit.flush()
        audit = _audit(stack)
        for action in ("take_control", "engage", "target_source", "gripper", "release_control"):
            assert ("olivia", action, "ok") in audit, action
        page.goto(f"{stack.base_url}/ui/logout")
        page.wait_for_url(f"{stack.base_url}/ui/login")
        wait_for(lambda: cid not in stack.ui.server.get_clients(), 10, "the tab's socket to close")
        page.goto(f"{stack.base_url}/ui/")
        assert page.url == f"{stack.base_url}/ui/login"
        assert context.request.get(f"{stack.base_url}/api/v1/me").status == 401
        assert ("olivia", "logout", "ok") in _audit(stack)
    finally:
        context.close()
