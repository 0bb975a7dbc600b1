"""Zenoh session configuration, key names, settings mapping, exports and the CLI entry."""

from __future__ import annotations

import json

import pytest

import sim
from sim.errors import BackendError
from sim.zenoh_session import (
    UR_JOINT_NAMES,
    ZenohConfig,
    open_session,
    ros_key,
    session_config,
)
from tests.sim.test_zenoh_backend import free_endpoint


def _get(zc, key):
    return json.loads(zc.get_json(key))


def test_exports():
    from sim import RobotSim, RobotSimConfig, ZenohBackend, ZenohConfig  # noqa: F401
    from sim.zenoh_backend import __all__ as names

    for name in ("RobotSim", "RobotSimConfig", "ZenohBackend", "ZenohConfig"):
        assert name in sim.__all__
    import sim.zenoh_backend as zb

    for name in names:
        assert hasattr(zb, name)


def test_keys_follow_the_ros2dds_bridge():
    assert ros_key("/right_arm/joint_states") == "right_arm/joint_states"
    assert ros_key("/right_arm/joint_states", "/cell1/") == "cell1/right_arm/joint_states"
    zc = ZenohConfig(namespace_prefix="cell1", namespaces={"right_arm": "ur/right"})
    assert zc.key("right_arm", "joint_states") == "cell1/ur/right/joint_states"
    assert (
        zc.key("left_arm", "forward_velocity_controller/commands")
        == "cell1/left_arm/forward_velocity_controller/commands"
    )
    assert zc.joints("left_arm") == UR_JOINT_NAMES
    with pytest.raises(BackendError, match="empty topic"):
        ros_key("/")


def test_default_listens_on_loopback_only_without_scouting():
    zc = session_config(ZenohConfig())
    assert _get(zc, "mode") == "peer"
    assert _get(zc, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(zc, "scouting/multicast/enabled") is False
    assert _get(zc, "scouting/gossip/enabled") is False
    client = session_config(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert _get(client, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_bad_configs_are_clear_errors(tmp_path):
    with pytest.raises(BackendError, match="client mode needs at least one endpoint"):
        session_config(ZenohConfig(mode="client"))
    with pytest.raises(BackendError, match=r"zenoh\.mode"):
        ZenohConfig(mode="satellite")  # type: ignore[arg-type]
    with pytest.raises(BackendError, match="state_timeout_s"):
        ZenohConfig(state_timeout_s=0)
    with pytest.raises(BackendError, match=r"joint_names\.right_arm"):
        ZenohConfig(joint_names={"right_arm": ("a", "a")})
    with pytest.raises(BackendError, match="does not exist"):
        session_config(ZenohConfig(config_file=tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(BackendError, match="not valid"):
        session_config(ZenohConfig(config_file=bad))
    with pytest.raises(BackendError, match="cannot set"):
        session_config(ZenohConfig(connect=("not an endpoint",)))


def test_json5_config_file_is_the_base(tmp_path):
    ep = free_endpoint()
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "// a Zenoh JSON5 file\n{\n  mode: 'peer',\n"
        f"  listen: {{ endpoints: ['{ep}'] }},\n"
        "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },\n}\n"
    )
    zc = session_config(ZenohConfig(config_file=path, connect=("tcp/127.0.0.1:1",)))
    assert _get(zc, "listen/endpoints") == [ep]
    assert _get(zc, "connect/endpoints") == ["tcp/127.0.0.1:1"]
    # The file's listen endpoint is where a peer finds this session.
    import time

    s = open_session(ZenohConfig(config_file=path))
    other = open_session(ZenohConfig(connect=(ep,)))
    got: list[bytes] = []
    try:
        s.declare_subscriber("probe", lambda sample: got.append(sample.payload.to_bytes()))
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 5:
            other.put("probe", b"hello")
            time.sleep(0.02)
        assert got and got[0] == b"hello"
    finally:
        other.close()
        s.close()


def test_settings_map_into_the_zenoh_config(tmp_path, monkeypatch):
    from server.backends import zenoh_config
    from server.errors import SettingsError
    from server.settings import load_settings

    s = load_settings(
        data_dir=tmp_path,
        backend="zenoh",
        zenoh={
            "mode": "client",
            "connect": ["tcp/127.0.0.1:7447"],
            "namespace_prefix": "cell1",
            "namespaces": {"right_arm": "ur_right"},
            "joint_names": {"right_arm": [f"right_{n}" for n in UR_JOINT_NAMES]},
        },
    )
    zc = zenoh_config(s.zenoh)
    assert zc.mode == "client" and zc.connect == ("tcp/127.0.0.1:7447",)
    assert zc.key("right_arm", "joint_states") == "cell1/ur_right/joint_states"
    assert zc.joints("right_arm")[0] == "right_shoulder_pan_joint"
    assert zc.state_timeout_s == 0.1
    monkeypatch.setenv("REPLICA_ZENOH_CONFIG", str(tmp_path / "z.json5"))
    assert zenoh_config(load_settings(data_dir=tmp_path).zenoh).config_file == tmp_path / "z.json5"
    bad = load_settings(data_dir=tmp_path, zenoh={"joint_names": {"right_arm": ["a", "a"]}})
    with pytest.raises(SettingsError, match=r"joint_names\.right_arm"):
        zenoh_config(bad.zenoh)


def test_build_backend_picks_the_zenoh_backend(tmp_path):
    from server.backends import build_backend
    from server.settings import load_settings

    s = load_settings(data_dir=tmp_path, backend="zenoh", zenoh={"listen": [free_endpoint()]})
    import server.backends as sb

    old, sb.STARTUP_WAIT_S = sb.STARTUP_WAIT_S, 0.01
    try:
        backend = build_backend(s, sim.paper_cell())
    finally:
        sb.STARTUP_WAIT_S = old
    try:
        assert isinstance(backend, sim.ZenohBackend)
        assert isinstance(backend, sim.RobotBackend)
        assert backend.robots == ("left_arm", "right_arm")
        assert "no joint state" in backend.fault("left_arm")
    finally:
        backend.close()


def test_robot_sim_cli_rejects_unknown_arms_and_bad_settings(capsys):
    from server.cli import main

    for args, message in (
        (["--robots", "third_arm"], "third_arm"),
        (["--rate-hz", "0"], "rate_hz"),
        (["--zenoh-mode", "client"], "client mode needs"),
        (["--zenoh-listen", "nonsense"], "listen/endpoints"),
    ):
        assert main(["robot-sim", "--duration", "0.1", *args]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
