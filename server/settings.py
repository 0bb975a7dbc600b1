"""The one settings object of replica (`REPLICA_` environment prefix, optional TOML file).

Precedence, highest first: explicit keyword arguments (the CLI's flags), environment
variables (`REPLICA_PORT=9000`, nested with `__`: `REPLICA_CONTROL__RATE_HZ=250`), the TOML file
named by `--config` / `REPLICA_CONFIG`, then the defaults below.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, create_model, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

# The loop settings a user may give: name -> (bounds, description). Their types and defaults
# are `sim.LoopConfig`'s, declared once there (the box default once in `sim.config`);
# `LoopSettings` is built from both, so the two cannot drift apart.
_LOOP_SETTINGS: dict[str, tuple[dict[str, float], str]] = {
    "rate_hz": ({"gt": 0, "le": 2000}, "Control loop rate [Hz]."),
    "kp": ({"gt": 0}, "Proportional gain of x_dot = kp (x - x_bar) [1/s]."),
    "feedforward": ({}, "Add J_Phi(p) v_primary to follower commands."),
    "max_speed_mps": ({"gt": 0}, "Follower Cartesian speed limit [m/s]."),
    "max_joint_speed_rps": ({"gt": 0}, "Joint speed limit [rad/s]."),
    "watchdog_timeout_s": ({"gt": 0}, "Primary target timeout [s]."),
    "blend_s": ({"ge": 0}, "Map switch blend time [s]."),
    "max_gradient": ({"gt": 0}, "Map admission: largest allowed max gradient over the box."),
    "workspace_lo_m": (
        {},
        "Lower corner of the workspace box of arms whose cell entry names none [m].",
    ),
    "workspace_hi_m": (
        {},
        "Upper corner of the workspace box of arms whose cell entry names none [m].",
    ),
}


def _loop_settings_model() -> type[BaseModel]:
    import typing
    from dataclasses import fields

    from sim.loop_config import LoopConfig

    hints = typing.get_type_hints(LoopConfig)
    defaults = {f.name: f.default for f in fields(LoopConfig)}
    spec: dict[str, Any] = {
        name: (hints[name], Field(defaults[name], description=text, **bounds))  # type: ignore[arg-type]
        for name, (bounds, text) in _LOOP_SETTINGS.items()
    }
    return create_model(  # type: ignore[call-overload, no-any-return]
        "LoopSettings",
        __doc__="Control loop and safety (see sim/); env: `REPLICA_CONTROL__RATE_HZ=250`.",
        __module__=__name__,
        **spec,
    )


LoopSettings = _loop_settings_model()


class ZenohSettings(BaseModel):
    """Zenoh transport for real arms (backend = "zenoh")."""

    config_file: Path | None = Field(None, description="Zenoh JSON5 configuration file.")
    mode: Literal["peer", "client"] = "peer"
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to.")
    listen: list[str] = Field(default_factory=list, description="Endpoints to listen on.")
    namespace_prefix: str = Field("", description="Bridge namespace prefixed to every key.")
    state_timeout_s: float = Field(0.1, gt=0, description="Joint states older than this: fault.")
    namespaces: dict[str, str] = Field(
        default_factory=dict, description="Robot -> ROS namespace of its driver (default: name)."
    )
    joint_names: dict[str, list[str]] = Field(
        default_factory=dict, description="Robot -> joint names (default: the UR driver's)."
    )
    gripper_joint: str = Field("gripper", description="Gripper joint name in joint_states.")


class Settings(BaseSettings):
    """Everything replica can be told. Build it with `load_settings()`."""

    model_config = SettingsConfigDict(
        env_prefix="REPLICA_",
        env_nested_delimiter="__",
        extra="forbid",
        validate_default=True,
    )

    host: str = Field("127.0.0.1", description="REST bind address.")
    port: int = Field(8000, ge=0, le=65535, description="REST port (0: pick a free one).")
    ui_port: int = Field(8080, ge=0, le=65535, description="Viser UI port.")
    data_dir: Path = Field(Path("data"), description="Folder for the database and the token.")
    config: Path | None = Field(None, description="TOML settings file.")
    ui: bool = Field(True, description="Start the Viser operator UI.")
    loop: bool = Field(True, description="Start the control loop with the robot backend.")
    cell: Path | dict[str, Any] | None = Field(
        None,
        description="Cell file (TOML: arms, models, poses, namespaces, boxes), or a [cell] "
        "table in the --config file; none: the paper's two-arm cell.",
    )
    backend: Literal["mujoco", "zenoh"] = Field("mujoco", description="Robot backend.")
    api_token: str | None = Field(
        None, description="Bearer token for /api/v1; generated and stored when unset."
    )
    cors_origins: list[str] = Field(default_factory=list, description="Allowed CORS origins.")
    tls_cert: Path | None = Field(None, description="TLS certificate (PEM): serve HTTPS/WSS.")
    tls_key: Path | None = Field(None, description="TLS private key (PEM) of tls_cert.")
    session_ttl_s: float = Field(
        8 * 3600.0, gt=0, le=30 * 86400, description="Lifetime of a login session [s]."
    )
    login_max_failures: int = Field(
        5, ge=1, le=1000, description="Failed logins a client may make per login_window_s."
    )
    login_window_s: float = Field(
        60.0, gt=0, le=86400, description="Window of the login rate limit [s]."
    )
    max_body_bytes: int = Field(1 << 20, gt=0, description="Largest accepted request body.")
    demo: bool = Field(True, description="Preload the paper's Experiment 1 cell on first start.")
    default_method: str = Field("auto", description="Method used when a fit names none.")
    fit_workers: int = Field(1, ge=1, le=16, description="Map fits that may run at once.")
    fit_in_process: bool = Field(
        True, description="Fit maps in worker processes, keeping the API and loop responsive."
    )
    quality_spacing_m: float = Field(
        0.02, gt=0, le=0.5, description="Grid spacing of a map's quality over the box [m]."
    )
    stream_rate_hz: float = Field(
        50.0, ge=30, le=500, description="Rate of the WebSocket state stream [Hz]."
    )
    menagerie_dir: Path | None = Field(None, description="MuJoCo Menagerie folder (optional).")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    control: LoopSettings = Field(default_factory=LoopSettings)  # type: ignore[valid-type]
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)

    @field_validator("api_token")
    @classmethod
    def _token_not_blank(cls, value: str | None) -> str | None:
        if value is not None and len(value.strip()) < 16:
            raise ValueError("api_token must be at least 16 characters")
        return value

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key must be given together")
        for name in ("tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"{name}: file '{path}' does not exist")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        toml_path = _config_path(init_settings)
        if toml_path is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=toml_path))
        return tuple(sources)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "replica.sqlite3"


def _config_path(init_settings: PydanticBaseSettingsSource) -> Path | None:
    explicit = init_settings().get("config")
    raw = explicit if explicit is not None else os.environ.get("REPLICA_CONFIG")
    return Path(raw) if raw else None


def cell_of(settings: Settings, *, check: bool = True) -> Any:
    """The `sim.CellConfig` the settings name (checked against its models in MuJoCo when
    `check`); raises `sim.CellFileError` (a ReplicaError: `replica serve` exits 2)."""
    from sim.cell_file import cell_from_table, check_cell, load_cell

    if isinstance(settings.cell, dict):
        cell = cell_from_table(settings.cell, "[cell] table of the settings")
        if check:
            check_cell(cell, "[cell] table of the settings")
        return cell
    return load_cell(settings.cell, check=check)


def load_settings(**overrides: Any) -> Settings:
    """Build the settings from overrides (CLI flags), environment and TOML file.

    Overrides whose value is None are ignored, so unset CLI flags fall through.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    config = given.get("config")
    if config is not None and not Path(config).is_file():
        from server.errors import SettingsError

        raise SettingsError(f"config: file '{config}' does not exist")
    return Settings(**given)
