"""Build the robot backend named by the settings (`backend = "mujoco" | "zenoh"`).

`sim` never sees `Settings`: this module maps them into the backends' own config dataclasses.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Literal

STARTUP_WAIT_S = 3.0

if TYPE_CHECKING:
    from server.settings import Settings, ZenohSettings
    from sim.backend import RobotBackend
    from sim.zenoh_backend import ZenohConfig


def zenoh_config(zs: ZenohSettings) -> ZenohConfig:
    """The `sim.zenoh_backend.ZenohConfig` of `ZenohSettings` (the same fields, see
    server/settings.py).

    The Zenoh JSON5 file is `zenoh.config_file` (`REPLICA_ZENOH__CONFIG_FILE`,
    `--zenoh-config`), or else the file named by `REPLICA_ZENOH_CONFIG`.
    """
    from sim.errors import BackendError
    from sim.zenoh_backend import ZenohConfig

    fields = zs.model_dump()
    if fields["config_file"] is None and os.environ.get("REPLICA_ZENOH_CONFIG"):
        fields["config_file"] = Path(os.environ["REPLICA_ZENOH_CONFIG"])
    try:
        return ZenohConfig(**fields)
    except BackendError as exc:
        from server.errors import SettingsError

        raise SettingsError(str(exc)) from None


def build_backend(settings: Settings, cell: object) -> RobotBackend:
    """The backend for `cell` (a `sim.CellConfig`) selected by `settings.backend`.

    Imports lazily so a MuJoCo-only server never loads Zenoh, and vice versa.
    """
    if settings.backend == "mujoco":
        from sim import MujocoBackend

        return MujocoBackend(cell)
    if settings.backend == "zenoh":
        from sim.zenoh_backend import ZenohBackend

        robots = tuple(arm.name for arm in cell.arms)  # type: ignore[attr-defined]
        backend = ZenohBackend(robots, zenoh_config(settings.zenoh).for_cell(cell))
        # Give arms that are already up a moment to report, so the loop does not start with a
        # "no joint state yet" fault; arms that come later are picked up after a reset.
        backend.wait_for_states(STARTUP_WAIT_S)
        return backend
    from server.errors import SettingsError

    raise SettingsError(f"backend: unknown backend '{settings.backend}' (use mujoco or zenoh)")


def zenoh_link_config(
    connect: list[str], listen: list[str], mode: Literal["peer", "router"] = "peer"
) -> ZenohConfig:
    """The server <-> controller link on the given endpoints, scouting off."""
    from sim.errors import BackendError
    from sim.zenoh_backend import ZenohConfig

    try:
        return ZenohConfig(mode=mode, connect=tuple(connect), listen=tuple(listen))
    except BackendError as exc:
        from server.errors import SettingsError

        raise SettingsError(f"controller: {exc}") from None
