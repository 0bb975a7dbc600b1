"""The services: plain classes shared by the REST routes and the operator UI."""

from server.services.bundle import Services
from server.services.maps import MapService, MapServiceConfig
from server.services.teleop import TeleopConfig, TeleopService
from server.services.workspaces import WorkspaceService

__all__ = [
    "MapService",
    "MapServiceConfig",
    "Services",
    "TeleopConfig",
    "TeleopService",
    "WorkspaceService",
]
