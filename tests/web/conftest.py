"""Fixtures for the UI's browser tests: the real replica stack (SQLite in a temp folder, the
MuJoCo twin, the control loop, the services, the UI through `server.ui_wiring`) served by
uvicorn on a free loopback port, and Debian's chromium driven by Playwright.

Every wait is bounded; servers and browsers are stopped in the fixtures' teardown.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.bench.ui import CHROMIUM, CHROMIUM_FLAGS  # the same headless chromium

SCREENSHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
TOKEN = "web-tests-token-0123456789abcdef"
HOME_M = (0.6, 0.3, 1.15)  # the primary's home tcp position (sim.config.HOME_TCP_M)
DOWN_WXYZ = (0.0, 1.0, 0.0, 0.0)  # gripper pointing down


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.05):
    """Poll `predicate` until it returns a truthy value (returned) or fail after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


@dataclass
class Stack:
    """A running replica: its services, the UI and the REST base URL."""

    services: Any
    base_url: str
    app: Any = None

    @property
    def ui(self) -> Any:
        return self.services.runtime.ui

    @property
    def loop(self) -> Any:
        return self.services.runtime.loop

    def snapshot(self) -> Any:
        return self.loop.snapshot()

    def operator_target(self) -> np.ndarray | None:
        target = self.services.teleop.state().primary_target
        return None if target is None else np.asarray(target.position, dtype=float)

    def follower_map(self, robot: str = "right_arm") -> Any:
        map_id = self.services.teleop.assignments()[robot]
        return self.services.maps.get_map(map_id)

    def settle(self) -> None:
        """Back to a clear, disengaged loop with nobody holding control."""
        teleop = self.services.teleop
        teleop.reset()
        state = self.ui.control.state
        if state.owner is not None:
            self.ui.control.release(state.owner)
        wait_for(lambda: not self.snapshot().estop, 5, "the loop to reset")


@contextlib.contextmanager
def running_stack(data_dir: Path, **settings: Any) -> Iterator[Stack]:
    """A replica stack on free loopback ports (settings beyond the tests' defaults given)."""
    import uvicorn

    from server.app import create_app
    from server.settings import load_settings

    options = dict(
        data_dir=data_dir,
        port=0,
        ui_port=0,
        api_token=TOKEN,
        demo=True,
        loop=True,
        ui=True,
        log_level="warning",
        # The browser, the UI and this test share the server's process: a 0.2 s heartbeat
        # gap there is load, not what these tests judge (tests/server/test_controller_process
        # judges the heartbeat itself).
        controller={"server_timeout_s": 2.0},
    )
    options.update(settings)
    app = create_app(load_settings(**options))
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=0,
        log_level="warning",
        lifespan="on",
        ws_per_message_deflate=False,  # as `replica serve`
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-web-tests", daemon=True)
    thread.start()
    try:
        wait_for(lambda: server.started or not thread.is_alive(), 90, "the server to start")
        if not server.started:
            raise RuntimeError("the replica server did not start (see the log above)")
        port = server.servers[0].sockets[0].getsockname()[1]
        services = app.state.services
        assert services.runtime.ui is not None, services.runtime.problems
        assert services.runtime.loop is not None, services.runtime.problems
        yield Stack(services=services, base_url=f"http://127.0.0.1:{port}", app=app)
    finally:
        server.should_exit = True
        thread.join(timeout=30)


@pytest.fixture(scope="package")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with running_stack(tmp_path_factory.mktemp("replica-ui")) as s:
        yield s


@pytest.fixture(scope="package")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is not installed (Debian package chromium)")
    with sync_playwright() as pw:
        instance = pw.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS, timeout=60_000
        )
        try:
            yield instance
        finally:
            instance.close()


def open_tab(
    browser: Any, stack: Stack, contexts: list[Any], account: tuple[str, str] = ("olga", "operator")
) -> Any:
    """A logged-in UI tab (through the login proxy on the REST port) in a new context."""
    from server.ui_proxy import browser_session

    before = set(stack.ui.server.get_clients())
    context = browser.new_context(viewport={"width": 1100, "height": 720})
    contexts.append(context)
    context.add_cookies([browser_session(stack.app, stack.base_url, *account)])
    page = context.new_page()
    page.set_default_timeout(30_000)
    page.goto(f"{stack.base_url}/ui/", timeout=60_000)
    page.get_by_role("button", name="E-STOP", exact=True).wait_for(state="visible", timeout=60_000)
    new = wait_for(lambda: set(stack.ui.server.get_clients()) - before, 30, "the tab to connect")
    page.client_id = next(iter(new))
    client = stack.ui.server.get_clients()[page.client_id]
    wait_for(lambda: client.camera.image_width > 0, 30, "the tab to report its camera")
    return page


@pytest.fixture(scope="package")
def tabs(browser: Any, stack: Stack) -> Iterator[tuple[Any, Any]]:
    """Two UI tabs, each in its own browser context (two operators), opened once: loading the
    viser client into a software-rendered browser is the slowest step of these tests."""
    contexts: list[Any] = []
    try:
        yield open_tab(browser, stack, contexts), open_tab(browser, stack, contexts)
    finally:
        for context in contexts:
            # A browser already gone must not hide the test's result.
            with contextlib.suppress(Exception):
                context.close()


@pytest.fixture
def clear(stack: Stack) -> Iterator[Stack]:
    """The stack disengaged, reset, nobody in control, the target home; again afterwards."""
    stack.settle()
    stack.services.teleop.set_primary_target(list(HOME_M), list(DOWN_WXYZ))
    yield stack
    stack.services.teleop.disengage()
    stack.settle()


def screenshot(page: Any, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path
