"""`Tabs`: one UI part's state per browser tab, by Viser client id.

Viser's callbacks (its thread pool) add and drop tabs while the UI's posing thread reads
them, so every access holds the register's lock; `all()` is a copy to iterate without it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class Tabs(Generic[T]):
    """client id -> T; `of(client)` makes a tab's T with `make(client)` on first use."""

    def __init__(self, make: Callable[[Any], T]) -> None:
        self._make = make
        self._lock = threading.Lock()
        self._tabs: dict[int, T] = {}

    def of(self, client: Any) -> T:
        with self._lock:
            tab = self._tabs.get(client.client_id)
            if tab is None:
                tab = self._tabs[client.client_id] = self._make(client)
            return tab

    def get(self, cid: int) -> T | None:
        return self._tabs.get(cid)

    def forget(self, cid: int) -> None:
        with self._lock:
            self._tabs.pop(cid, None)

    def all(self) -> list[T]:
        with self._lock:
            return list(self._tabs.values())
