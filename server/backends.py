"""Build the robot backend named by the settings (`backend = "mujoco" | "zenoh"`).

`sim` never sees `Settings`: this module maps them into the backends' own config dataclasses.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from server.settings import Settings, ZenohSettings
    from sim.backend import RobotBackend
    from sim.zenoh_backend import ZenohConfig


def zenoh_config(zs: ZenohSettings) -> ZenohConfig:
    """Map `ZenohSettings` into `sim.zenoh_backend.ZenohConfig`."""
    from sim.zenoh_backend import ZenohConfig

    return ZenohConfig(
        mode=zs.mode,
        connect=tuple(zs.connect),
        listen=tuple(zs.listen),
        config_file=zs.config_file,
        namespace_prefix=zs.namespace_prefix,
        state_timeout_s=zs.state_timeout_s,
        namespaces=dict(getattr(zs, "namespaces", {}) or {}),
        joint_names={k: tuple(v) for k, v in (getattr(zs, "joint_names", {}) or {}).items()},
    )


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
        return ZenohBackend(robots, zenoh_config(settings.zenoh))
    from server.errors import SettingsError

    raise SettingsError(f"backend: unknown backend '{settings.backend}' (use mujoco or zenoh)")
