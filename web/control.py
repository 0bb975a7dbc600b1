"""Who holds control across browser tabs: at most one tab commands, the others watch.

Taking control is always granted (the operator at the new tab is in charge); control is
never handed on implicitly when its holder leaves, so a tab nobody looks at never starts
commanding. The e-stop is not subject to control: every tab can stop the cell.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class ControlState:
    """owner: client id holding control, or None; clients: connected ids, in connect order."""

    owner: int | None
    clients: tuple[int, ...]

    def holds(self, client_id: int) -> bool:
        return self.owner is not None and self.owner == client_id


class ControlArbiter:
    """Thread-safe owner register; listeners hear every change (called outside the lock)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = ControlState(owner=None, clients=())
        self._listeners: list[Callable[[ControlState], None]] = []

    def on_change(self, listener: Callable[[ControlState], None]) -> None:
        self._listeners.append(listener)

    @property
    def state(self) -> ControlState:
        return self._state

    def may_command(self, client_id: int) -> bool:
        return self._state.holds(client_id)

    def connect(self, client_id: int) -> ControlState:
        return self._update(lambda s: _state(s.owner, (*s.clients, client_id)))

    def disconnect(self, client_id: int) -> ControlState:
        def change(s: ControlState) -> ControlState:
            owner = None if s.owner == client_id else s.owner
            return _state(owner, tuple(c for c in s.clients if c != client_id))

        return self._update(change)

    def take(self, client_id: int) -> ControlState:
        """Give control to `client_id` (must be connected); the previous holder watches."""

        def change(s: ControlState) -> ControlState:
            if client_id not in s.clients:
                raise KeyError(f"client_id: {client_id} is not connected")
            return _state(client_id, s.clients)

        return self._update(change)

    def release(self, client_id: int) -> ControlState:
        """Give up control; does nothing unless `client_id` holds it."""
        return self._update(lambda s: _state(None, s.clients) if s.owner == client_id else s)

    def _update(self, change: Callable[[ControlState], ControlState]) -> ControlState:
        with self._lock:
            before = self._state
            self._state = change(before)
            after = self._state
        if after != before:
            for listener in list(self._listeners):
                listener(after)
        return after


def _state(owner: int | None, clients: tuple[int, ...]) -> ControlState:
    unique = tuple(dict.fromkeys(clients))
    return ControlState(owner=owner if owner in unique else None, clients=unique)
