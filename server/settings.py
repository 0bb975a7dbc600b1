"""The one settings object of replica (`REPLICA_` environment prefix, optional TOML file).

Precedence, highest first: explicit keyword arguments (the CLI's flags), environment
variables (`REPLICA_PORT=9000`, nested with `__`: `REPLICA_CONTROL__RATE_HZ=250`), the TOML file
named by `--config` / `REPLICA_CONFIG`, then the defaults below.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)


class LoopSettings(BaseModel):
    """Control loop and safety (see sim/); env: `REPLICA_CONTROL__RATE_HZ=250`."""

    rate_hz: float = Field(500.0, gt=0, le=2000, description="Control loop rate [Hz].")
    kp: float = Field(2.0, gt=0, description="Proportional gain of x_dot = kp (x - x_bar) [1/s].")
    feedforward: bool = Field(True, description="Add J_Phi(p) v_primary to follower commands.")
    max_speed_mps: float = Field(0.25, gt=0, description="Follower Cartesian speed limit [m/s].")
    max_joint_speed_rps: float = Field(1.0, gt=0, description="Joint speed limit [rad/s].")
    watchdog_timeout_s: float = Field(0.2, gt=0, description="Primary target timeout [s].")
    blend_s: float = Field(1.0, ge=0, description="Map switch blend time [s].")
    max_gradient: float = Field(
        50.0, gt=0, description="Map admission: largest allowed max gradient over the box."
    )
    workspace_lo_m: tuple[float, float, float] = Field(
        (0.2, -0.2, 0.85), description="Lower corner of every workspace box [m], workspace frame."
    )
    workspace_hi_m: tuple[float, float, float] = Field(
        (1.0, 0.8, 1.45), description="Upper corner of every workspace box [m], workspace frame."
    )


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


class ControllerSettings(BaseModel):
    """The controller process(es) and their Zenoh link; env: `REPLICA_CONTROLLER__CONNECT`."""

    connect: list[str] = Field(
        default_factory=list,
        description="Zenoh endpoints of controllers running elsewhere (none: start a child).",
    )
    listen: list[str] = Field(
        default_factory=list,
        description="Endpoints the link listens on (serve: default a free loopback port).",
    )
    cell_key: str = Field(
        "paper", pattern=r"^[A-Za-z0-9_\-]+$", description="The <cell> of the keys replica/<cell>/."
    )
    split: list[str] = Field(
        default_factory=list,
        description="Arms of each child controller, e.g. ['left_arm', 'right_arm'] for two "
        "(none: one child drives every arm).",
    )
    in_process: bool = Field(
        False, description="Run the control loop inside serve (no controller process)."
    )
    heartbeat_period_s: float = Field(0.05, gt=0, le=1, description="Server heartbeat period [s].")
    server_timeout_s: float = Field(
        0.2, gt=0, description="Heartbeat silence after which a controller stops its arms [s]."
    )
    lost_timeout_s: float = Field(
        0.15, gt=0, description="State silence after which serve reports a controller lost [s]."
    )
    command_timeout_s: float = Field(
        1.0, gt=0, description="How long a command waits for every controller's answer [s]."
    )
    state_rate_hz: float = Field(
        50.0, gt=0, le=1000, description="Rate of each controller's decimated state key [Hz]."
    )
    sched_fifo_priority: int | None = Field(
        10,
        ge=1,
        le=99,
        description="SCHED_FIFO priority of a controller's loop thread "
        "(where the process may; null: normal scheduling).",
    )
    start_timeout_s: float = Field(
        30.0, gt=0, description="How long serve waits for its controllers to report [s]."
    )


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
    backend: Literal["mujoco", "zenoh"] = Field("mujoco", description="Robot backend.")
    api_token: str | None = Field(
        None, description="Bearer token for /api/v1; generated and stored when unset."
    )
    cors_origins: list[str] = Field(default_factory=list, description="Allowed CORS origins.")
    max_body_bytes: int = Field(1 << 20, gt=0, description="Largest accepted request body.")
    demo: bool = Field(True, description="Preload the paper's Experiment 1 cell on first start.")
    default_method: str = Field("auto", description="Method used when a fit names none.")
    primary_robot: str = Field(
        "left_arm", description="Robot the operator drives when no cell names one (--no-loop)."
    )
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
    control: LoopSettings = Field(default_factory=LoopSettings)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    controller: ControllerSettings = Field(default_factory=ControllerSettings)

    @field_validator("api_token")
    @classmethod
    def _token_not_blank(cls, value: str | None) -> str | None:
        if value is not None and len(value.strip()) < 16:
            raise ValueError("api_token must be at least 16 characters")
        return value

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
