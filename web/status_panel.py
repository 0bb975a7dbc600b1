"""The operator UI's readout of the loop: the state line under each tab's E-STOP and the
Status folder (rate, tick times, faults, each arm), refreshed at `status_rate_hz`.

A part of `web.ui.OperatorUI`; the texts come from `web.status`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from web.status import loop_state, status_markdown
from web.tabs import Tabs

WAITING = "_waiting for the loop…_"


@dataclass
class _TabStatus:
    client: Any
    safety: Any = None
    status: Any = None


class StatusReadout:
    """Every tab's loop state line and status folder."""

    def __init__(self) -> None:
        self._tabs = Tabs(_TabStatus)

    def build_safety(self, client: Any) -> None:
        """The state line (in the tab's current GUI container: its safety window)."""
        self._tabs.of(client).safety = client.gui.add_markdown("")

    def build_status(self, client: Any) -> None:
        """The Status folder."""
        with client.gui.add_folder("Status"):
            self._tabs.of(client).status = client.gui.add_markdown(WAITING)

    def forget(self, cid: int) -> None:
        self._tabs.forget(cid)

    def built(self, cid: int) -> bool:
        tab = self._tabs.get(cid)
        return tab is not None and tab.status is not None

    @staticmethod
    def text(snap: Any) -> str:
        """The status folder's text for `snap` (made once per refresh, shown in every tab)."""
        return status_markdown(snap) if snap is not None else WAITING

    def show(self, cid: int, snap: Any, text: str | None = None) -> None:
        """Show `snap` in tab cid (nothing before the first snapshot)."""
        tab = self._tabs.get(cid)
        if tab is None or tab.status is None or snap is None:
            return
        if tab.safety is not None:
            fault = f" · {snap.fault}" if snap.fault else ""
            tab.safety.content = f"**{loop_state(snap)}**{fault}"
        tab.status.content = text if text is not None else status_markdown(snap)
