"""Where the recorder gets the loop's state from: a `StateSource`.

The recorder never runs on the loop's path: the callback it subscribes only appends the
snapshot to a bounded queue. Today the source is the in-process `ControlLoop`
(`add_listener`); a controller in another process publishing its state over Zenoh is
another implementation of the same two methods.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class StateSource(Protocol):
    """A stream of `LoopSnapshot`s, one per loop tick."""

    def subscribe(self, callback: Callable[[Any], None]) -> Callable[[], None]:
        """Call `callback(snapshot)` for every tick from now on; returns the unsubscribe."""
        ...

    def yield_to_producer(self) -> None:
        """Return when doing Python work now would not delay the producer (at once for a
        producer in another process)."""
        ...


class LoopSource:
    """`StateSource` of an in-process `sim.ControlLoop`."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop

    def subscribe(self, callback: Callable[[Any], None]) -> Callable[[], None]:
        self.loop.add_listener(callback)
        return lambda: self.loop.remove_listener(callback)

    def yield_to_producer(self) -> None:
        # The writer's encoding is Python: run it in the gaps between ticks (see
        # ControlLoop.yield_to_ticks), so that it never holds the GIL when a tick is due.
        self.loop.yield_to_ticks(clear_s=0.5e-3, timeout_s=0.004)
