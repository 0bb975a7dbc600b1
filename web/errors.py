"""Errors of the operator UI package."""

from __future__ import annotations

from mapping.errors import ReplicaError


class UIError(ReplicaError):
    """Base of the errors raised by `web`."""


class UIConfigError(UIError, ValueError):
    """Invalid UI configuration (the message names the field and the problem)."""
