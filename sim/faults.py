"""Why the arms are stopped: fault codes (an enum) with the message the operator reads.

Code decides (latching, what clears a fault); the message explains. `LoopSnapshot.fault` keeps
the message (`"watchdog: no primary target for 0.202 s ..."`) and `fault_code` the code's name.
"""

from __future__ import annotations

import enum

__all__ = ["Fault"]


class Fault(enum.Enum):
    """A reason the arms are stopped. Values are the message prefixes."""

    ESTOP = "e-stop"
    """E-stop latched (API, UI or a controller command); `reset` clears it."""
    WATCHDOG = "watchdog"
    """Engaged and no primary target for `watchdog_timeout_s`; clears when targets return."""
    BACKEND = "backend"
    """The arms could not be read or commanded (stale Zenoh state, closed twin)."""
    CONTROL = "control"
    """The map or the IK raised."""
    SERVER_SILENT = "server silent"
    """A controller heard no server heartbeat for `server_timeout_s`; `reset` clears it."""
    CONTROLLER_LOST = "controller lost"
    """(Server side) a controller left (liveliness) or its state stopped; `reset` clears it
    once it is back."""

    def message(self, detail: str | None = None) -> str:
        """The operator's message: `"<prefix>: <detail>"` (`"e-stop"` alone)."""
        return self.value if not detail else f"{self.value}: {detail}"

    @classmethod
    def of(cls, name: str | None) -> Fault | None:
        """The code of a `fault_code` name (None for None or an unknown name)."""
        if name is None:
            return None
        return cls.__members__.get(name)
