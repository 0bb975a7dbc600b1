"""The Zenoh settings are `sim.ZenohConfig`'s fields: env vars and [zenoh] keys reach it."""

from __future__ import annotations

import dataclasses

import pytest

from server.backends import zenoh_config
from server.settings import ZenohSettings, load_settings
from sim.zenoh_session import ZenohConfig


def test_zenoh_settings_are_the_zenoh_config_fields():
    names = {f.name for f in dataclasses.fields(ZenohConfig)}
    assert set(ZenohSettings.model_fields) == names
    # The defaults agree too, so the server's default is a ZenohConfig() as sim builds it.
    assert ZenohConfig(**ZenohSettings().model_dump()) == ZenohConfig()


def test_env_var_and_config_file_key_reach_the_backend_config(tmp_path, monkeypatch):
    cfg = tmp_path / "replica.toml"
    cfg.write_text(
        '[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\nstate_timeout_s = 0.25\n'
        '[zenoh.namespaces]\nright_arm = "ur/right"\n'
    )
    monkeypatch.setenv("REPLICA_ZENOH__NAMESPACE_PREFIX", "cell7")
    monkeypatch.setenv("REPLICA_ZENOH__GRIPPER_JOINT", "finger_joint")
    zc = zenoh_config(load_settings(data_dir=tmp_path, config=cfg).zenoh)
    assert zc.mode == "client" and zc.connect == ("tcp/127.0.0.1:7447",)
    assert zc.state_timeout_s == 0.25 and zc.gripper_joint == "finger_joint"
    assert zc.key("right_arm", "joint_states") == "cell7/ur/right/joint_states"
    assert zc.key("left_arm", "joint_states") == "cell7/left_arm/joint_states"


def test_bad_zenoh_settings_name_the_field(tmp_path, monkeypatch):
    from pydantic import ValidationError

    monkeypatch.setenv("REPLICA_ZENOH__MODE", "router")  # serve's own link only, not the arms'
    with pytest.raises(ValidationError, match="mode"):
        load_settings(data_dir=tmp_path)
    monkeypatch.delenv("REPLICA_ZENOH__MODE")
    monkeypatch.setenv("REPLICA_ZENOH__STATE_TIMEOUT_S", "0")
    with pytest.raises(ValidationError, match="state_timeout_s"):
        load_settings(data_dir=tmp_path)
