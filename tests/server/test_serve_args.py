import pytest

from server.cli import build_parser
from server.commands.serve import settings_from_args
from server.errors import SettingsError


def parse(*argv):
    argv = ["serve", *argv]
    return build_parser(argv).parse_args(argv)


def test_flags_map_into_settings(tmp_path, monkeypatch):
    monkeypatch.delenv("REPLICA_PORT", raising=False)
    args = parse(
        "--host", "0.0.0.0", "--port", "0", "--ui-port", "9001",
        "--data-dir", str(tmp_path), "--no-ui", "--no-loop", "--no-demo",
        "--backend", "zenoh",
        "--zenoh-connect", "tcp/127.0.0.1:7447", "--zenoh-connect", "tcp/127.0.0.1:7448",
        "--zenoh-listen", "tcp/127.0.0.1:7450",
        "--controller-connect", "tcp/127.0.0.1:7460",
    )  # fmt: skip
    s = settings_from_args(args)
    assert (s.host, s.port, s.ui_port, s.data_dir) == ("0.0.0.0", 0, 9001, tmp_path)
    assert (s.ui, s.loop, s.demo, s.backend) == (False, False, False, "zenoh")
    assert s.zenoh.connect == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]
    assert s.zenoh.listen == ["tcp/127.0.0.1:7450"]
    assert s.controller.connect == ["tcp/127.0.0.1:7460"]  # no child: drive that controller


def test_controller_command_refuses_unknown_arms(capsys):
    from server.cli import main

    assert main(["controller", "--arms", "left_arm,nose"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "replica: error: --arms: ['nose'] are not arms of the cell ['left_arm', 'right_arm']"
    ]


def test_unset_flags_fall_through_to_env_and_toml(tmp_path, monkeypatch):
    cfg = tmp_path / "replica.toml"
    cfg.write_text('port = 9100\ndefault_method = "rdiff"\n[control]\nrate_hz = 250\n')
    monkeypatch.setenv("REPLICA_UI_PORT", "9200")
    s = settings_from_args(parse("--config", str(cfg)))
    assert (s.port, s.ui_port, s.default_method, s.control.rate_hz) == (9100, 9200, "rdiff", 250)
    assert s.ui is True and s.loop is True


def test_bad_settings_are_clear_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("REPLICA_CONTROL__RATE_HZ", "-3")
    with pytest.raises(SettingsError, match=r"control\.rate_hz"):
        settings_from_args(parse())
    monkeypatch.delenv("REPLICA_CONTROL__RATE_HZ")
    with pytest.raises(SettingsError, match="does not exist"):
        settings_from_args(parse("--config", str(tmp_path / "missing.toml")))
