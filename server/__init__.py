"""The replica service: registries, REST API, CLI (the composition root)."""

from server.errors import ServerError, SettingsError
from server.settings import LoopSettings, Settings, ZenohSettings, load_settings

__all__ = [
    "LoopSettings",
    "ServerError",
    "Settings",
    "SettingsError",
    "ZenohSettings",
    "load_settings",
]
