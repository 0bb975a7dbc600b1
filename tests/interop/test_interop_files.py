"""Default suite (no bridge needed): the interop pieces agree with the files they share with
the deployment: one bridge config, the compose command's flags, the scripts."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import yaml

from server.bench.ros2_bridge import BRIDGE_CONFIG, CYCLONEDDS_LOOPBACK, dds_env

REPO = Path(__file__).resolve().parents[2]
MAIN_RS = REPO / "interop" / "bridge" / "src" / "main.rs"


def _compose_bridge() -> dict:
    compose = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    return compose["services"]["zenoh-bridge-ros2dds"]


def test_the_suite_runs_the_bridge_config_compose_mounts():
    host, container, *_ = _compose_bridge()["volumes"][0].split(":")
    assert (REPO / "docker" / host).resolve() == BRIDGE_CONFIG.resolve()
    command = _compose_bridge()["command"]
    assert command[command.index("--config") + 1] == container


def test_the_bridge_binary_takes_every_flag_of_the_compose_command():
    # The suite's bridge is our build of the plugin; it must accept what the upstream image is
    # given in compose (and the suite uses the same flags, see server/bench/ros2_bridge.py).
    known = set(re.findall(r'"(--?[a-z-]+)"', MAIN_RS.read_text()))
    flags = {a for a in _compose_bridge()["command"] if str(a).startswith("-")}
    assert flags <= known, flags - known
    bench = (REPO / "server" / "bench" / "ros2_bridge.py").read_text()
    start_bridge = bench.split("def start_bridge", 1)[1].split("\ndef ", 1)[0]
    assert set(re.findall(r'"(--[a-z-]+)"', start_bridge)) <= known


def test_dds_processes_stay_on_loopback():
    env = dds_env(123)
    assert env["ROS_DOMAIN_ID"] == "123" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["CYCLONEDDS_URI"] == CYCLONEDDS_LOOPBACK
    assert '<NetworkInterface name="lo"/>' in CYCLONEDDS_LOOPBACK
    assert "<AllowMulticast>false</AllowMulticast>" in CYCLONEDDS_LOOPBACK
    assert re.findall(r'address="([^"]+)"', CYCLONEDDS_LOOPBACK) == ["127.0.0.1"]


def test_interop_script_parses_and_runs_the_marker():
    script = REPO / "scripts" / "interop.sh"
    subprocess.run(["bash", "-n", str(script)], check=True)
    text = script.read_text()
    assert "-m interop" in text and "--locked" in text and "REPLICA_INTEROP_CACHE" in text
    assert (REPO / "interop" / "bridge" / "Cargo.lock").is_file()  # what --locked builds


def test_bridge_round_trips_are_matched_by_values_from_both_ends():
    from server.bench.zenoh import _match_round_trips

    a, b, c = (0.1,) * 6, (0.2,) * 6, (0.3,) * 6
    # Sent: a (warm-up), b, a again, c, b (lost on the way); the driver decoded a, b, a, c
    # plus close()'s zero. b was superseded before a tick; c's state never arrived.
    log = [("r", 1.0, a), ("r", 2.0, b), ("r", 3.0, a), ("r", 4.0, c), ("r", 5.0, b)]
    decoded = [
        {"robot": "r", "data": list(a), "applied_stamp": [10, 0]},
        {"robot": "r", "data": list(b), "applied_stamp": None},
        {"robot": "r", "data": list(a), "applied_stamp": [12, 500_000_000]},
        {"robot": "r", "data": list(c), "applied_stamp": [13, 0]},
        {"robot": "r", "data": [0.0] * 6, "applied_stamp": [14, 0]},
    ]
    arrivals = {"r": {10.0: 1.5, 12.5: 3.25, 14.0: 9.0}}
    rt, counts = _match_round_trips(log, 1, decoded, arrivals)
    assert rt == [0.25]  # only the measured, applied, arrived one: the second a
    assert counts == {"matched": 4, "unmatched": 1, "states_lost": 1}
    assert len(log) - counts["matched"] == 1  # the last b: a lost command
