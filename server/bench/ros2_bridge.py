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
import os
import random
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

from server.child_process import ChildProcess
from server.errors import ServerError

REPO = Path(__file__).resolve().parents[2]
BRIDGE_CONFIG = REPO / "docker" / "zenoh-bridge-ros2dds.json5"
BRIDGE_CACHE = Path(
    os.environ.get("REPLICA_INTEROP_CACHE", Path.home() / ".cache" / "replica" / "interop")
)
BRIDGE_BINARY = BRIDGE_CACHE / "target" / "release" / "replica-ros2dds-bridge"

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


# Kept under its old name: the bench and the interop tests know the bridge's processes as this.
Child = ChildProcess


def start_bridge(
    endpoint: str, domain: int, *, namespace: str = "/", config: Path = BRIDGE_CONFIG
) -> ChildProcess:
    """The bridge as a router listening on `endpoint` (loopback), ready when returned."""
    args = [str(bridge_binary()), "--config", str(config), "--mode", "router"]
    args += ["--listen", endpoint, "--no-multicast-scouting", "--namespace", namespace]
    return ChildProcess(args, "replica-ros2dds-bridge: ready", env=dds_env(domain)).wait_ready()


def start_driver(
    domain: int,
    robots: str = "left_arm,right_arm",
    *,
    extra: tuple[str, ...] = (),
    record: Path | None = None,
) -> ChildProcess:
    """`python -m interop.dds_driver` on `domain`, ready (its DDS entities exist) when returned."""
    args = [sys.executable, "-m", "interop.dds_driver", "--robots", robots]
    args += ["--domain", str(domain), *extra]
    if record is not None:
        args += ["--record", str(record)]
    return ChildProcess(args, "dds-driver: ready", env=dds_env(domain)).wait_ready(120.0)


@contextlib.contextmanager
def bridge_and_driver(
    endpoint: str, robots: str, *, record: Path | None = None, namespace: str = "/"
) -> Iterator[tuple[ChildProcess, ChildProcess]]:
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
