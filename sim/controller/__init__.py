"""The controller as a node over Zenoh: `ControllerNode` (runs next to the arms) and
`ControllerClient` (what `replica serve` drives it with). Keys and payloads: `sim.controller.keys`
and docs/controller.md."""

from __future__ import annotations

from sim.controller.keys import Keys

__all__ = ["Keys"]
