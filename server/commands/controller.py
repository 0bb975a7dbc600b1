"""`replica controller`: the control loop of a cell (or of some of its arms) as its own
process, a node on Zenoh (keys in docs/controller.md).

    replica controller --listen tcp/127.0.0.1:7450            # next to the robots
    replica serve --controller-connect tcp/127.0.0.1:7450     # the server, anywhere

`replica serve` starts one as a child by default. The robot backend, loop and safety settings
are the same settings as serve's (`--config`, `REPLICA_*`); the flags below are the link's.
Prints `controller: ready ...` once it serves; SIGINT/SIGTERM stop the arms and exit 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--cell", type=Path, metavar="FILE", help="the cell (default: the paper's)")
    add("--arms", metavar="A,B", help="drive only these arms of the cell (default: all)")
    add("--id", default="c0", help="this controller's name in the keys (default c0)")
    add("--listen", action="append", metavar="EP", help="link endpoint to listen on")
    add("--connect", action="append", metavar="EP", help="link endpoint to connect to")
    add("--config", type=Path, help="TOML settings file")
    add("--backend", choices=["mujoco", "zenoh"], help="robot backend (default mujoco)")
    add("--duration", type=float, metavar="S", help="stop after S seconds")
    add("--parent-pid", type=int, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    import logging

    from server.errors import SettingsError
    from server.settings import load_settings

    if args.parent_pid:
        from server.lifeline import die_with

        die_with(args.parent_pid, signal.SIGTERM)
    try:
        settings = load_settings(config=args.config, backend=args.backend)
    except Exception as exc:  # pydantic's ValidationError: one line
        raise SettingsError(f"settings: {exc}".splitlines()[0]) from None
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(levelname)s %(name)s: %(message)s"
    )
    node = build_node(settings, args)
    done = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        node.start()
        arms = ",".join(node.loop.arm_names)
        print(
            f"controller: ready id={node.id} arms={arms} keys={node.keys.root}/ "
            f"rate={settings.control.rate_hz:g}Hz sched_fifo={node.loop.sched_fifo}",
            flush=True,
        )
        done.wait(args.duration)
    finally:
        node.stop()
        node.loop.backend.close()
    return 0


def build_node(settings: Any, args: argparse.Namespace) -> Any:
    """The node of `args` (cell, arms, link) with its loop and backend, not started."""
    from server.backends import build_backend, zenoh_link_config
    from server.errors import SettingsError
    from server.runtime import cell_for, cell_from_file, loop_config
    from sim import ControlLoop
    from sim.controller.node import ControllerNode, NodeConfig
    from sim.core import model_cell
    from sim.errors import SimError

    cell = cell_for(settings) if args.cell is None else cell_from_file(args.cell)
    arms = tuple(a for a in (args.arms or "").split(",") if a) or cell.names
    unknown = [a for a in arms if a not in cell.names]
    if unknown:
        raise SettingsError(f"--arms: {unknown} are not arms of the cell {list(cell.names)}")
    c = settings.controller
    link = zenoh_link_config(connect=list(args.connect or []), listen=list(args.listen or c.listen))
    try:
        node_config = NodeConfig(
            cell_key=c.cell_key,
            controller_id=args.id,
            zenoh=link,
            server_timeout_s=c.server_timeout_s,
            state_rate_hz=c.state_rate_hz,
        )
    except SimError as exc:
        raise SettingsError(str(exc)) from None
    backend = build_backend(settings, model_cell(cell, arms))
    try:
        config = loop_config(settings, sched_fifo_priority=c.sched_fifo_priority)
        loop = ControlLoop(cell, backend, config, arms=arms)
    except BaseException:
        backend.close()
        raise
    return ControllerNode(loop, node_config)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run(argparse.Namespace()))
