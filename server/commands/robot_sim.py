"""`replica robot-sim`: simulated UR arms behind Zenoh, the robot side of `--backend zenoh`.

    replica robot-sim --zenoh-listen tcp/127.0.0.1:7447 --cell sim/cells/three_arms.toml

Runs a MuJoCo twin of the cell (`--cell FILE`; default the paper's; all its arms unless
`--robots` names some), with each arm under its cell namespace, subscribes to each arm's
`<ns>/forward_velocity_controller/commands`, publishes `<ns>/joint_states` at `--rate-hz`,
and stops an arm whose commands stop for `--command-timeout-s`. Prints one `robot-sim: ready`
line when it serves, and its counters as one JSON line when it stops (SIGINT / SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--cell", type=Path, metavar="FILE", help="cell file (TOML; default: the paper's cell)")
    add("--robots", default=None, help="comma-separated arms to serve (default: every arm)")
    add("--zenoh-listen", action="append", metavar="EP", help="Zenoh endpoint to listen on")
    add("--zenoh-connect", action="append", metavar="EP", help="Zenoh endpoint to connect to")
    add("--zenoh-mode", choices=["peer", "client"], default="peer", help="Zenoh session mode")
    add("--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 configuration file")
    add("--namespace-prefix", default="", help="bridge namespace prefixed to every key")
    add("--rate-hz", type=float, default=500.0, help="joint_states rate [Hz] (default 500)")
    add(
        "--command-timeout-s",
        type=float,
        default=0.1,
        help="stop an arm after this long without a command [s] (default 0.1)",
    )
    add(
        "--fixed-rate",
        action="store_true",
        help="tick only on the clock, like a ros2_control loop (default: also on commands)",
    )
    add("--duration", type=float, default=None, help="stop after this many seconds")


def config_from_args(args: argparse.Namespace, cell: Any = None) -> Any:
    from server.errors import SettingsError
    from sim.errors import BackendError
    from sim.robot_sim import RobotSimConfig
    from sim.zenoh_session import ZenohConfig, session_config

    if args.robots is None:
        robots = tuple(cell.names) if cell is not None else ("left_arm", "right_arm")
    else:
        robots = tuple(r.strip() for r in str(args.robots).split(",") if r.strip())
    try:
        zc = ZenohConfig(
            mode=args.zenoh_mode,
            connect=tuple(args.zenoh_connect or ()),
            listen=tuple(args.zenoh_listen or ()),
            config_file=args.zenoh_config,
            namespace_prefix=args.namespace_prefix,
        )
        session_config(zc)  # bad endpoints or modes fail here, before the twin is built
        if cell is not None:
            zc = zc.for_cell(cell)
        return RobotSimConfig(
            robots,
            zc,
            rate_hz=args.rate_hz,
            command_timeout_s=args.command_timeout_s,
            fixed_rate=args.fixed_rate,
        )
    except BackendError as exc:
        raise SettingsError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from sim.cell_file import load_cell
    from sim.mujoco_backend import MujocoBackend
    from sim.robot_sim import RobotSim

    cell = load_cell(getattr(args, "cell", None))
    config = config_from_args(args, cell)
    unknown = [r for r in config.robots if r not in cell.names]
    if unknown:
        from server.errors import SettingsError

        raise SettingsError(f"robots: {unknown} are not arms of the cell {list(cell.names)}")
    twin = MujocoBackend(cell)
    sim = RobotSim(twin, config)
    stop = threading.Event()

    def _on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        sim.start()
        endpoints = ",".join([*config.zenoh.listen, *config.zenoh.connect]) or "(config file)"
        print(
            f"robot-sim: ready robots={','.join(config.robots)} endpoints={endpoints} "
            f"rate_hz={config.rate_hz:g} stats={sim.stats_key}",
            flush=True,
        )
        end = None if args.duration is None else time.monotonic() + args.duration
        while not stop.wait(0.05) and sim.running:
            if end is not None and time.monotonic() >= end:
                break
    finally:
        sim.stop()
        twin.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(json.dumps({"robot_sim": [st.__dict__ for st in sim.stats()]}), flush=True)
    if sim.error is not None:
        print(f"replica: error: {sim.error}", file=sys.stderr)
        return 1
    return 0
