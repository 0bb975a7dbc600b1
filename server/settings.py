"""The one settings object of replica (`REPLICA_` environment prefix, optional TOML file).

Precedence, highest first: explicit keyword arguments (the CLI's flags), environment
variables (`REPLICA_PORT=9000`, nested with `__`: `REPLICA_CONTROL__RATE_HZ=250`), the TOML file
named by `--config` / `REPLICA_CONFIG`, then the defaults below.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

# The loop settings a user may give: name -> (bounds, description). Their types and defaults
# are `sim.LoopConfig`'s, declared once there (the box default once in `sim.config`);
# `LoopSettings` is built from both, so the two cannot drift apart.
_LOOP_SETTINGS: dict[str, tuple[dict[str, Any], str]] = {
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


def _settings_model(
    name: str,
    doc: str,
    config: type,
    spec: dict[str, tuple[dict[str, Any], str]],
    types: dict[str, Any] | None = None,
) -> type[BaseModel]:
    """A pydantic model of the `spec` fields of the frozen dataclass `config`: their types and
    defaults are the dataclass's (tuples read as lists and mappings as dicts, the shapes a TOML
    file, an env var's JSON and `model_dump_json` carry), bounds and descriptions the spec's.
    `types` narrows a field's type for users (a value the dataclass allows internally)."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(config)
    spec_fields: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        if f.name not in spec:
            continue
        bounds, text = spec[f.name]
        if f.default_factory is not dataclasses.MISSING:
            default: dict[str, Any] = {"default_factory": f.default_factory}
        else:
            default = {"default": f.default}
        hint = (types or {}).get(f.name, _settings_type(hints[f.name]))
        spec_fields[f.name] = (hint, Field(description=text, **default, **bounds))
    missing = sorted(set(spec) - set(spec_fields))
    if missing:  # a renamed dataclass field must not silently drop its setting
        raise TypeError(f"{name}: {config.__name__} has no fields {missing}")
    return create_model(  # type: ignore[call-overload, no-any-return]
        name,
        __doc__=doc,
        __module__=__name__,
        # Defaults pass validation too, so a default `()` reads as `[]` like a given value.
        __config__=ConfigDict(validate_default=True),
        **spec_fields,
    )


def _settings_type(hint: Any) -> Any:
    """The settings' type of a dataclass field's type: `tuple[X, ...]` -> `list[X]`,
    `Mapping[K, V]` -> `dict[K, V]` (recursively), anything else as it is."""
    import collections.abc
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return list[_settings_type(args[0])]  # type: ignore[misc]
    if origin in (collections.abc.Mapping, dict):
        return dict[_settings_type(args[0]), _settings_type(args[1])]  # type: ignore[misc]
    return hint


def _loop_settings_model() -> type[BaseModel]:
    from sim.loop_config import LoopConfig

    return _settings_model(
        "LoopSettings",
        "Control loop and safety (see sim/); env: `REPLICA_CONTROL__RATE_HZ=250`.",
        LoopConfig,
        _LOOP_SETTINGS,
    )


LoopSettings = _loop_settings_model()

# The Zenoh settings: name -> (bounds, description). Their types and defaults are
# `sim.ZenohConfig`'s, declared once there; the server builds that with
# `ZenohConfig(**settings.zenoh.model_dump())` (see server/backends.py).
_ZENOH_SETTINGS: dict[str, tuple[dict[str, Any], str]] = {
    "config_file": ({}, "Zenoh JSON5 configuration file."),
    "mode": ({}, "peer or client."),
    "connect": ({}, "Endpoints to connect to."),
    "listen": ({}, "Endpoints to listen on."),
    "namespace_prefix": ({}, "Bridge namespace prefixed to every key."),
    "state_timeout_s": ({"gt": 0}, "Joint states older than this: fault."),
    "namespaces": ({}, "Robot -> ROS namespace of its driver (default: name)."),
    "joint_names": ({}, "Robot -> joint names (default: the UR driver's)."),
    "gripper_joint": ({}, "Gripper joint name in joint_states."),
}


def _zenoh_settings_model() -> type[BaseModel]:
    from sim.zenoh_session import ZenohConfig

    return _settings_model(
        "ZenohSettings",
        'Zenoh transport for real arms (backend = "zenoh"); env: `REPLICA_ZENOH__MODE=client`.',
        ZenohConfig,
        _ZENOH_SETTINGS,
        # A router is what serve's own controller link is; the arms' link is peer or client.
        types={"mode": Literal["peer", "client"]},
    )


ZenohSettings = _zenoh_settings_model()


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
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)  # type: ignore[valid-type]
    controller: ControllerSettings = Field(default_factory=ControllerSettings)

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
