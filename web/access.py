"""Who each UI tab is, when the UI is served behind a login (see `server/ui_proxy.py`).

The login proxy opens each tab's WebSocket to Viser with a one-time ticket header; the
`AccessPort` it attaches names the account behind a ticket. A tab without a known account is
closed; an observer's tab keeps the view, the status and the E-STOP but loses every driving
control, and any command it still sends is refused. Every command a tab gives is handed to
the port's `record` (the audit trail). Without an attached port (the UI used on its own, as
in its unit tests) every tab may drive, as before.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

log = logging.getLogger(__name__)
TICKET_HEADER = "x-replica-ticket"


@dataclass(frozen=True)
class Viewer:
    """The account behind a tab. client: its address; ticket: what the proxy sent."""

    name: str
    role: str
    may_drive: bool
    client: str = ""
    ticket: str = ""


@runtime_checkable
class AccessPort(Protocol):
    def viewer(self, ticket: str | None) -> Viewer | None:
        """The account the proxy let in with `ticket`, or None."""
        ...

    def record(self, viewer: Viewer, action: str, detail: str = "", outcome: str = "ok") -> None:
        """Append a command to the audit trail (must not block)."""
        ...


def audit_action(what: str) -> tuple[str, str]:
    """The UI's name of a command -> (audit action, detail)."""
    head, _, rest = what.partition(" ")
    if what in ("take control", "release control"):
        return what.replace(" ", "_"), ""
    if head in ("estop", "engage", "disengage", "reset"):
        return head, rest
    if head == "gripper":
        return "gripper", rest
    if head in ("target", "nudge"):
        return "target_source", ""
    if head == "refit":
        return "refit", rest
    return head, rest


class TabAccess:
    """The UI's register of who each tab (Viser client id) is.

    control: the UI's `ControlArbiter`; server(): the running Viser server; notify(cid,
    title, body): tell a tab.
    """

    def __init__(
        self, control: Any, server: Callable[[], Any], notify: Callable[..., None]
    ) -> None:
        self._control = control
        self._server = server
        self._notify = notify
        self._port: AccessPort | None = None
        self._viewers: dict[int, Viewer] = {}
        self._who: dict[int, Any] = {}
        self._lock = threading.Lock()

    def attach(self, port: AccessPort) -> None:
        self._port = port
        self._control.on_change(lambda _state: self._show_who())

    @property
    def enabled(self) -> bool:
        return self._port is not None

    def viewer(self, cid: int) -> Viewer | None:
        return self._viewers.get(cid)

    def admit(self, cid: int) -> bool:
        """Identify a new tab before it gets any control; False (and the tab closed) when
        nobody logged in opened it."""
        if self._port is None:
            return True
        viewer = self._port.viewer(_ticket(self._server(), cid))
        if viewer is None:
            log.warning("ui: tab %s came without a valid login ticket: closed", cid)
            _close(self._server(), cid)
            return False
        with self._lock:
            self._viewers[cid] = viewer
        return True

    def connected(self, client: Any, driving: Iterable[Any]) -> None:
        """The tab's panel is built: take an observer's `driving` widgets away, show who."""
        cid = client.client_id
        viewer = self._viewers.get(cid)
        if self._port is None or viewer is None:
            return
        if not viewer.may_drive:
            for widget in driving:
                widget.visible = False
        self._who[cid] = client.gui.add_markdown(self._who_text(cid), order=-1000)
        self._show_who()

    def disconnected(self, cid: int) -> None:
        with self._lock:
            self._viewers.pop(cid, None)
            self._who.pop(cid, None)

    def allows(self, cid: int, what: str) -> bool:
        """May tab `cid` give command `what` (the E-STOP: always)? Refusals are recorded."""
        if self._port is None or what == "estop":
            return True
        viewer = self._viewers.get(cid)
        if viewer is not None and viewer.may_drive:
            return True
        if viewer is not None:
            action, detail = audit_action(what)
            self._port.record(viewer, action, detail, outcome="denied")
        self._notify(cid, f"{what} refused", "Your account may watch and stop, not drive.")
        return False

    def record(self, cid: int, what: str, outcome: str = "ok") -> None:
        viewer = self._viewers.get(cid)
        if self._port is None or viewer is None:
            return
        action, detail = audit_action(what)
        try:
            self._port.record(viewer, action, detail, outcome)
        except Exception:
            log.exception("ui: audit of %s failed", what)

    def release(self, cid: int) -> None:
        if self._control.state.holds(cid):
            self._control.release(cid)
            self.record(cid, "release control")

    def _who_text(self, cid: int) -> str:
        viewer = self._viewers.get(cid)
        owner = self._control.state.owner
        holder = self._viewers.get(owner) if owner is not None else None
        if owner is None:
            held = "nobody"
        elif holder is None:
            held = f"tab {owner}"
        else:
            held = f"{holder.name}" + (" (you)" if owner == cid else "")
        me = "?" if viewer is None else f"{viewer.name} ({viewer.role})"
        return f"Logged in as **{me}** · control: **{held}** · [Log out](/ui/logout)"

    def _show_who(self) -> None:
        for cid, markdown in list(self._who.items()):
            try:
                markdown.content = self._who_text(cid)
            except Exception:  # the tab went away meanwhile
                log.debug("ui: who-panel of %s not updated", cid)


def _connection(server: Any, cid: int) -> Any:
    # Viser keeps each client's WebSocket connection (with its request headers) here.
    return getattr(getattr(server, "_websock_server", None), "_live_connections", {}).get(cid)


def _ticket(server: Any, cid: int) -> str | None:
    conn = _connection(server, cid)
    request = getattr(conn, "request", None)
    return None if request is None else request.headers.get(TICKET_HEADER)


def _close(server: Any, cid: int) -> None:
    conn = _connection(server, cid)
    loop = getattr(getattr(server, "_websock_server", None), "_background_event_loop", None)
    if conn is None or loop is None:
        return
    asyncio.run_coroutine_threadsafe(conn.close(1008, "log in first"), loop)


__all__ = ["AccessPort", "TabAccess", "Viewer", "audit_action"]
