"""The operator UI's commands: the E-STOP, take / release control, engage, disengage, reset
and the gripper, in every tab; and the one gate every command of a tab goes through (may
this tab command, did it work, tell the tab, record it).

A part of `web.ui.OperatorUI`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mapping.errors import ReplicaError
from web.status import control_markdown
from web.tabs import Tabs

log = logging.getLogger("web.ui")


@dataclass
class _TabCommands:
    """One tab's command buttons."""

    client: Any
    estop: Any = None
    banner: Any = None
    take: Any = None
    release: Any = None
    engage: Any = None
    disengage: Any = None
    reset: Any = None
    gripper_open: Any = None
    gripper_close: Any = None


class CommandPanel:
    """The command buttons of every tab and the gate of every tab's commands.

    teleop: the `TeleopPort`; control: the `ControlArbiter`; access: the `TabAccess`;
    engage(): what Engage does (the port's engage and holding the target where it is);
    notify(cid, title, body): tell a tab; refreshed(): called after a command worked.
    """

    def __init__(
        self,
        cell: Any,
        teleop: Any,
        control: Any,
        access: Any,
        *,
        engage: Callable[[], None],
        notify: Callable[..., None],
        refreshed: Callable[[], None],
    ) -> None:
        self.cell = cell
        self.teleop = teleop
        self.control = control
        self.access = access
        self._engage = engage
        self._notify = notify
        self._refreshed = refreshed
        self._tabs = Tabs(_TabCommands)

    # ----------------------------------------------------------------- building

    def build_estop(self, client: Any) -> None:
        """The E-STOP button (in the tab's current GUI container: its safety window)."""
        cid = client.client_id
        tab = self._tabs.of(client)
        tab.estop = client.gui.add_button("E-STOP", color="red", hint="Stop every arm now")
        tab.estop.on_click(lambda _e: self.run(cid, "estop", self.teleop.estop, any_tab=True))

    def build_control(self, client: Any) -> None:
        """Who holds control, and the take / release buttons."""
        gui = client.gui
        cid = client.client_id
        tab = self._tabs.of(client)
        tab.banner = gui.add_markdown(control_markdown(self.control.state, cid))
        tab.take = gui.add_button("Take control", color="blue")
        tab.take.on_click(lambda _e: self.take(cid))
        tab.release = gui.add_button("Release control", disabled=True)
        tab.release.on_click(lambda _e: self.access.release(cid))

    def build_drive(self, client: Any) -> None:
        """Engage, disengage, reset and the gripper buttons."""
        gui = client.gui
        cid = client.client_id
        tab = self._tabs.of(client)
        tab.engage = gui.add_button("Engage", color="green", disabled=True)
        tab.engage.on_click(lambda _e: self.run(cid, "engage", self._engage))
        tab.disengage = gui.add_button("Disengage", disabled=True)
        tab.disengage.on_click(lambda _e: self.run(cid, "disengage", self.teleop.disengage))
        tab.reset = gui.add_button("Reset", disabled=True)
        tab.reset.on_click(lambda _e: self.run(cid, "reset", self.teleop.reset))
        tab.gripper_open = gui.add_button("Open gripper", disabled=True)
        tab.gripper_open.on_click(lambda _e: self._gripper(cid, "Open"))
        tab.gripper_close = gui.add_button("Close gripper", disabled=True)
        tab.gripper_close.on_click(lambda _e: self._gripper(cid, "Close"))

    def forget(self, cid: int) -> None:
        self._tabs.forget(cid)

    def driving_widgets(self, cid: int) -> list[Any]:
        """Tab cid's buttons an observer does not get (all but the E-STOP)."""
        tab = self._tabs.get(cid)
        if tab is None:
            return []
        widgets = (tab.take, tab.release, tab.engage, tab.disengage, tab.reset)
        return [w for w in (*widgets, tab.gripper_open, tab.gripper_close) if w is not None]

    def built(self, cid: int) -> bool:
        tab = self._tabs.get(cid)
        return tab is not None and tab.banner is not None

    # ----------------------------------------------------------------- showing

    def show(self, cid: int, widgets: Any | None) -> None:
        """Tab cid's banner; its buttons' states too when `widgets` (a `WidgetStates`)."""
        tab = self._tabs.get(cid)
        if tab is None or tab.banner is None:
            return
        tab.banner.content = control_markdown(self.control.state, cid)
        if widgets is None:
            return
        tab.take.disabled = not widgets.take_control
        tab.release.disabled = not widgets.release_control
        tab.engage.disabled = not widgets.engage
        tab.disengage.disabled = not widgets.disengage
        tab.reset.disabled = not widgets.reset
        tab.estop.disabled = not widgets.estop
        tab.gripper_open.disabled = not widgets.gripper
        tab.gripper_close.disabled = not widgets.gripper

    # ----------------------------------------------------------------- commands

    def run(self, cid: int, what: str, action: Any, *, any_tab: bool = False) -> bool:
        """Run a loop command for tab `cid` if it may; report refusals to that tab."""
        if not self.access.allows(cid, what):
            return False
        if not any_tab and not self.control.may_command(cid):
            self._notify(cid, f"{what} refused", "Take control first: another tab drives.")
            return False
        try:
            action()
        except ReplicaError as exc:
            self._notify(cid, f"{what} failed", str(exc))
            self.access.record(cid, what, outcome=f"failed: {exc}")
            return False
        except Exception as exc:
            log.exception("ui: %s failed", what)
            self._notify(cid, f"{what} failed", f"{type(exc).__name__}: {exc}")
            return False
        self.access.record(cid, what)
        self._refreshed()
        return True

    def take(self, cid: int) -> None:
        """Tab cid takes control (if its account may drive)."""
        if not self.access.allows(cid, "take control"):
            return
        try:
            self.control.take(cid)
        except KeyError as exc:
            log.warning("ui: %s", exc)
            return
        self.access.record(cid, "take control")

    def _gripper(self, cid: int, choice: str) -> None:
        closure = 1.0 if choice == "Close" else 0.0

        def act() -> None:
            for arm in self.cell.arms:
                self.teleop.set_gripper(arm.name, closure)

        self.run(cid, f"gripper {choice.lower()}", act)
