"""The ROS 2 side of the real-arm path as processes on loopback: zenoh-bridge-ros2dds (the
plugin linked into a Zenoh router, built by `scripts/interop.sh`) and the DDS driver
(`interop.dds_driver`, the MuJoCo twin behind the UR driver's DDS topics).

Both run with the environment a ROS 2 Jazzy machine limited to localhost has
(`ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`, a private `ROS_DOMAIN_ID`) plus a Cyclone DDS
configuration pinning DDS to the loopback interface, so nothing leaves 127.0.0.1. The bridge
reads the one config file docker/compose.yaml mounts, with the same command-line flags.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from server.errors import ServerError

REPO = Path(__file__).resolve().parents[2]
BRIDGE_CONFIG = REPO / "docker" / "zenoh-bridge-ros2dds.json5"
BRIDGE_CACHE = Path(
    os.environ.get("REPLICA_INTEROP_CACHE", Path.home() / ".cache" / "replica" / "interop")
)
BRIDGE_BINARY = BRIDGE_CACHE / "target" / "release" / "replica-ros2dds-bridge"
_PR_SET_PDEATHSIG = 1

# Loopback only: no multicast, the local host as the one static peer (what rmw_cyclonedds does
# for ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), and the loopback interface for the data. The
# bridge's plugin puts its own discovery settings in front of this; Cyclone merges the two.
CYCLONEDDS_LOOPBACK = (
    "<CycloneDDS><Domain>"
    '<General><Interfaces><NetworkInterface name="lo"/></Interfaces>'
    "<AllowMulticast>false</AllowMulticast></General>"
    "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>"
    '<Peers><Peer address="127.0.0.1"/></Peers></Discovery>'
    "</Domain></CycloneDDS>"
)


def bridge_binary() -> Path:
    """The built bridge (raises ServerError saying how to build it when it is missing)."""
    found = BRIDGE_BINARY if BRIDGE_BINARY.is_file() else shutil.which("replica-ros2dds-bridge")
    if not found:
        raise ServerError(
            f"zenoh-bridge-ros2dds: {BRIDGE_BINARY} is not built; run `bash scripts/interop.sh` "
            "once (it builds the bridge: up to ~1 h the first time on 2 cores)"
        )
    return Path(found)


def private_domain() -> int:
    """A DDS domain id for one run (so parallel runs and other DDS users do not mix)."""
    return random.SystemRandom().randrange(100, 200)


def dds_env(domain: int) -> dict[str, str]:
    """Environment of a DDS process (bridge or driver) on `domain`, loopback only."""
    return {
        **os.environ,
        "ROS_DOMAIN_ID": str(domain),
        "ROS_DISTRO": "jazzy",  # 16-byte gids in ros_discovery_info
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "CYCLONEDDS_URI": CYCLONEDDS_LOOPBACK,
        "RUST_LOG": os.environ.get("RUST_LOG", "warn"),
    }


class Child:
    """A child process whose stdout and stderr are drained into `lines`; `ready` when a line
    starts with `marker`."""

    def __init__(self, args: list[str], marker: str, env: dict[str, str]) -> None:
        self.args = args
        self.lines: list[str] = []
        self._marker = marker
        self._ready = threading.Event()
        self.proc = subprocess.Popen(
            args,
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=_die_with_parent,
        )
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith(self._marker):
                self._ready.set()

    def wait_ready(self, timeout_s: float = 60.0) -> Child:
        if not self._ready.wait(timeout_s):
            self.stop()
            tail = "".join(self.lines)[-3000:]
            raise ServerError(f"{Path(self.args[0]).name}: not ready within {timeout_s} s {tail}")
        return self

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after timeout_s; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies, even by SIGKILL (Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def start_bridge(
    endpoint: str, domain: int, *, namespace: str = "/", config: Path = BRIDGE_CONFIG
) -> Child:
    """The bridge as a router listening on `endpoint` (loopback), ready when returned."""
    args = [str(bridge_binary()), "--config", str(config), "--mode", "router"]
    args += ["--listen", endpoint, "--no-multicast-scouting", "--namespace", namespace]
    return Child(args, "replica-ros2dds-bridge: ready", dds_env(domain)).wait_ready()


def start_driver(
    domain: int,
    robots: str = "left_arm,right_arm",
    *,
    extra: tuple[str, ...] = (),
    record: Path | None = None,
) -> Child:
    """`python -m interop.dds_driver` on `domain`, ready (its DDS entities exist) when returned."""
    args = [sys.executable, "-m", "interop.dds_driver", "--robots", robots]
    args += ["--domain", str(domain), *extra]
    if record is not None:
        args += ["--record", str(record)]
    return Child(args, "dds-driver: ready", dds_env(domain)).wait_ready(120.0)


@contextlib.contextmanager
def bridge_and_driver(
    endpoint: str, robots: str, *, record: Path | None = None, namespace: str = "/"
) -> Iterator[tuple[Child, Child]]:
    """Bridge (router on `endpoint`) and driver on a private domain; both stopped afterwards."""
    domain = private_domain()
    bridge = start_bridge(endpoint, domain, namespace=namespace)
    try:
        driver = start_driver(domain, robots, record=record)
        try:
            yield bridge, driver
        finally:
            driver.stop()
    finally:
        bridge.stop()
