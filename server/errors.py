"""Errors of the server package (translated to 4xx JSON bodies by the app)."""

from __future__ import annotations

from mapping.errors import ReplicaError


class ServerError(ReplicaError):
    """Base of the errors raised by `server`."""


class SettingsError(ServerError, ValueError):
    """Invalid settings (the message names the setting)."""
