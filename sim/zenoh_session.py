"""Zenoh sessions for the robot link: configuration, opening, and ROS 2 bridge key names.

Defaults are safe on a shared machine: peers listen on loopback only and multicast / gossip
scouting are off, so a session talks only to the endpoints it is given.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from sim.errors import BackendError

UR_JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
"""Joint names published by the ROS 2 `ur_robot_driver` (without a tf prefix)."""

COMMAND_TOPIC = "forward_velocity_controller/commands"
STATE_TOPIC = "joint_states"
GRIPPER_TOPIC = "gripper_forward_controller/commands"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"


@dataclass(frozen=True)
class ZenohConfig:
    """How to reach the arms over Zenoh: the one declaration of these settings
    (`server.settings.ZenohSettings` takes its types and defaults from the fields below).

    mode: "peer" | "client" | "router"; ignored when `config_file` sets a mode.
    connect, listen: explicit endpoints (`tcp/127.0.0.1:7447`); a peer or router without
        listen endpoints listens on `tcp/127.0.0.1:0` (loopback, any free port).
    config_file: a Zenoh JSON5 configuration used as the base; scouting stays as the file says,
        `connect`/`listen` given here are added to it.
    namespace_prefix: the bridge namespace (`zenoh-bridge-ros2dds -n /cell1` -> "cell1").
    namespaces: robot -> ROS namespace of its driver (default: the robot's name).
    joint_names: robot -> joint names in command order (default: UR driver names).
    gripper_joint: name of the gripper joint in `joint_states` (its position is the closure).
    state_timeout_s: joint states older than this are a fault [s].
    """

    mode: Literal["peer", "client", "router"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    namespace_prefix: str = ""
    namespaces: Mapping[str, str] = field(default_factory=dict)
    joint_names: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    gripper_joint: str = "gripper"
    state_timeout_s: float = 0.1

    def __post_init__(self) -> None:
        # Settings arrive as lists and dicts (TOML, JSON); the config keeps immutable tuples.
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "namespaces", dict(self.namespaces))
        joints = {str(robot): tuple(names) for robot, names in dict(self.joint_names).items()}
        object.__setattr__(self, "joint_names", joints)
        if self.config_file is not None:
            object.__setattr__(self, "config_file", Path(self.config_file))
        if self.mode not in ("peer", "client", "router"):
            raise BackendError(f"zenoh.mode: '{self.mode}' is not peer, client or router")
        if not self.state_timeout_s > 0:
            raise BackendError(f"zenoh.state_timeout_s: must be > 0, got {self.state_timeout_s}")
        for robot, names in self.joint_names.items():
            if len(names) == 0 or len(set(names)) != len(names):
                raise BackendError(f"zenoh.joint_names.{robot}: need distinct names, got {names}")

    def namespace(self, robot: str) -> str:
        return self.namespaces.get(robot, robot)

    def for_cell(self, cell: Any) -> ZenohConfig:
        """This config with each arm's namespace and joint names taken from the cell (a
        `sim.CellConfig`, where arm facts live); names given here explicitly still win."""
        from dataclasses import replace

        namespaces = {a.name: a.namespace for a in cell.arms}
        namespaces.update(self.namespaces)
        joints = {a.name: tuple(a.joint_names) for a in cell.arms}
        joints.update(self.joint_names)
        return replace(self, namespaces=namespaces, joint_names=joints)

    def joints(self, robot: str) -> tuple[str, ...]:
        return tuple(self.joint_names.get(robot, UR_JOINT_NAMES))

    def key(self, robot: str, topic: str) -> str:
        """Zenoh key of ROS topic `/<namespace>/<topic>` as the bridge routes it."""
        return ros_key(f"/{self.namespace(robot)}/{topic}", self.namespace_prefix)


def ros_key(topic: str, namespace_prefix: str = "") -> str:
    """zenoh-bridge-ros2dds' key for a ROS 2 topic: leading `/` dropped, bridge namespace first.

    `ros_key("/right_arm/joint_states", "cell1") == "cell1/right_arm/joint_states"`.
    """
    parts = [p for p in namespace_prefix.strip("/").split("/") + topic.split("/") if p]
    if not parts:
        raise BackendError(f"zenoh key: empty topic '{topic}'")
    return "/".join(parts)


def session_config(config: ZenohConfig) -> Any:
    """A `zenoh.Config` for `config` (raises BackendError naming the bad part)."""
    import zenoh

    if config.config_file is not None:
        path = Path(config.config_file)
        if not path.is_file():
            raise BackendError(f"zenoh.config_file: '{path}' does not exist")
        try:
            zc = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise BackendError(f"zenoh.config_file: '{path}' is not valid: {exc}") from None
        _insert(zc, "connect/endpoints", [*_get(zc, "connect/endpoints"), *config.connect])
        if config.listen:
            _insert(zc, "listen/endpoints", [*_get(zc, "listen/endpoints"), *config.listen])
        return zc
    if config.mode == "client" and not config.connect:
        raise BackendError("zenoh.connect: client mode needs at least one endpoint to connect to")
    zc = zenoh.Config()
    _insert(zc, "mode", config.mode)
    _insert(zc, "connect/endpoints", list(config.connect))
    if config.mode != "client":
        _insert(zc, "listen/endpoints", list(config.listen) or [DEFAULT_LISTEN])
    _insert(zc, "scouting/multicast/enabled", False)
    _insert(zc, "scouting/gossip/enabled", False)
    # Keep retrying the configured endpoints quickly, so a restarted robot side (or a router)
    # is found again within about a second rather than the default back-off of minutes.
    _insert(zc, "connect/exit_on_failure", False)
    _insert(zc, "connect/timeout_ms", 5000 if config.mode == "client" else -1)
    _insert(
        zc,
        "connect/retry",
        {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5},
    )
    return zc


def open_session(config: ZenohConfig) -> Any:
    """Open a Zenoh session (raises BackendError when Zenoh refuses the configuration)."""
    import zenoh

    zc = session_config(config)
    try:
        return zenoh.open(zc)
    except Exception as exc:
        raise BackendError(f"zenoh: cannot open a {config.mode} session: {exc}") from None


def _insert(zc: Any, key: str, value: Any) -> None:
    try:
        zc.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise BackendError(f"zenoh config: cannot set {key}={value!r}: {exc}") from None


def _get(zc: Any, key: str) -> list[str]:
    try:
        value = json.loads(zc.get_json(key))
    except Exception:
        return []
    return list(value) if isinstance(value, list) else []
