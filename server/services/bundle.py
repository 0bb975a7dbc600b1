"""`Services`: everything the REST routes and the UI act through, built by `create_app`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from server.runtime import Runtime
from server.services.maps import MapService
from server.services.teleop import TeleopService
from server.services.workspaces import WorkspaceService
from server.settings import Settings
from server.store import Store


@dataclass(frozen=True)
class Services:
    """settings, store, the three services, and `runtime` (loop, backend, cell, UI handles)."""

    settings: Settings
    store: Store
    workspaces: WorkspaceService
    maps: MapService
    teleop: TeleopService
    runtime: Runtime
    token: str
    recordings: Any = None  # server.recording.RecordingService
