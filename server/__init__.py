"""The replica service: registries, REST API, CLI (the composition root)."""

from typing import Any

from server.errors import (
    ConflictError,
    FitError,
    ForbiddenError,
    InvalidInputError,
    NotFoundError,
    ServerError,
    SettingsError,
)
from server.settings import LoopSettings, Settings, ZenohSettings, load_settings

__all__ = [
    "ConflictError",
    "FitError",
    "ForbiddenError",
    "InvalidInputError",
    "LoopSettings",
    "NotFoundError",
    "ServerError",
    "Settings",
    "SettingsError",
    "ZenohSettings",
    "create_app",
    "load_settings",
]


def __getattr__(name: str) -> Any:
    # Lazy: `replica --help` must not pay for importing FastAPI.
    if name == "create_app":
        from server.app import create_app

        return create_app
    raise AttributeError(f"module 'server' has no attribute {name!r}")
