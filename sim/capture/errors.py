"""Errors of AprilTag capture."""

from __future__ import annotations

from sim.errors import SimError


class CaptureError(SimError, ValueError):
    """Bad capture input (the message names the field and the problem).

    `field` names the offending input (e.g. "image", "camera.K", "tag_map") so the server
    can put it into its error body.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field
