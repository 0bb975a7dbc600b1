"""The robot link's Zenoh profile (docker/zenoh-mtls-*.json5): mutual TLS and an access
control list, with real Zenoh sessions and certificates made here.

A router runs the documented router profile; replica and the cell connect as clients with the
documented client profile and their own certificates. replica's commands reach the cell and
the cell's joint states reach replica; nothing else passes, and a peer without a certificate
of the cell's CA cannot open a session at all.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tests.certs import TestCA

REPO = Path(__file__).resolve().parents[2]
ROUTER_PROFILE = REPO / "docker" / "zenoh-mtls-router.json5"
CLIENT_PROFILE = REPO / "docker" / "zenoh-mtls-replica.json5"
COMMAND = "right_arm/forward_velocity_controller/commands"
GRIPPER = "left_arm/gripper_forward_controller/commands"
STATE = "right_arm/joint_states"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _profile(path: Path, pki: Path, port: int, *, cert: str | None, folder: Path) -> zenoh.Config:
    """The documented profile with this test's PKI folder, port and certificate."""
    text = path.read_text().replace("/etc/replica/pki/", f"{pki}/")
    text = text.replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}")
    text = text.replace("tls/router.cell.local:7447", f"tls/localhost:{port}")
    if cert is not None:
        text = text.replace("/replica.pem", f"/{cert}.pem").replace("/replica.key", f"/{cert}.key")
    out = folder / f"{path.stem}-{cert or 'router'}.json5"
    out.write_text(text)
    return zenoh.Config.from_file(str(out))


class Inbox:
    """What a subscriber received, by key."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def wait_for(self, key: str, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if key in self.keys:
                    return True
            time.sleep(0.02)
        return False


@pytest.fixture
def link(tmp_path):
    pki = tmp_path / "pki"
    ca = TestCA(pki, "cell CA")
    for name in ("router", "replica", "cell", "stranger"):
        ca.issue(name)
    TestCA(tmp_path / "other-pki", "another CA").issue("rogue")
    port = _free_port()
    sessions: list[zenoh.Session] = []

    def open_as(cert: str | None, pki_dir: Path = pki) -> zenoh.Session:
        config = _profile(CLIENT_PROFILE, pki_dir, port, cert=cert, folder=tmp_path)
        if cert is None:  # a peer that trusts the router but has no certificate of its own
            config.insert_json5("transport/link/tls/connect_certificate", "null")
            config.insert_json5("transport/link/tls/connect_private_key", "null")
        session = zenoh.open(config)
        sessions.append(session)
        return session

    router = zenoh.open(_profile(ROUTER_PROFILE, pki, port, cert=None, folder=tmp_path))
    try:
        yield open_as, tmp_path
    finally:
        for session in sessions:
            session.close()
        router.close()


def test_replica_commands_the_cell_and_hears_its_states(link):
    open_as, _ = link
    cell, replica = open_as("cell"), open_as("replica")
    commands, states = Inbox(), Inbox()
    cell.declare_subscriber(COMMAND, commands)
    cell.declare_subscriber(GRIPPER, commands)
    replica.declare_subscriber(STATE, states)
    time.sleep(0.5)  # subscriptions reach the router
    replica.put(COMMAND, b"\x00")
    replica.put(GRIPPER, b"\x00")
    cell.put(STATE, b"\x00")
    assert commands.wait_for(COMMAND) and commands.wait_for(GRIPPER)
    assert states.wait_for(STATE)


def test_nobody_speaks_out_of_turn(link):
    open_as, _ = link
    cell, cell_2 = open_as("cell"), open_as("cell")
    replica, replica_2 = open_as("replica"), open_as("replica")
    # Valid certificates, but no subject of the ACL (two sessions: a session hears itself).
    stranger, stranger_2 = open_as("stranger"), open_as("stranger")
    at_cell, at_replica, at_stranger = Inbox(), Inbox(), Inbox()
    cell.declare_subscriber(COMMAND, at_cell)
    replica.declare_subscriber(STATE, at_replica)
    stranger.declare_subscriber(STATE, at_stranger)
    stranger.declare_subscriber(COMMAND, at_stranger)
    replica.declare_subscriber(COMMAND, at_replica)  # denied: replica does not read commands
    time.sleep(0.5)
    replica_2.put(STATE, b"spoofed state")  # replica may not publish joint states
    cell_2.put(COMMAND, b"spoofed command")  # the cell may not publish commands
    stranger_2.put(COMMAND, b"intruder")  # nor may anyone else
    replica_2.put("left_arm/other/topic", b"x")  # nor may replica outside its keys
    time.sleep(1.0)
    assert at_cell.keys == [] and at_replica.keys == []
    # The legitimate traffic still flows, and still not to the stranger.
    replica_2.put(COMMAND, b"\x00")
    cell_2.put(STATE, b"\x00")
    assert at_cell.wait_for(COMMAND) and at_replica.wait_for(STATE)
    assert COMMAND not in at_replica.keys
    time.sleep(0.3)
    assert at_stranger.keys == []


def test_a_peer_without_a_certificate_cannot_connect(link):
    open_as, tmp_path = link
    with pytest.raises(zenoh.ZError):
        open_as(None)
    # A certificate from another CA is refused too.
    with pytest.raises(zenoh.ZError):
        open_as("rogue", tmp_path / "other-pki")
