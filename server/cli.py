"""The `replica` command line: `serve`, `bench <suite>`, `robot-sim`, `users`, `record`,
`export`, `replay`.

Each command lives in its own module with `configure(parser)` and `run(args) -> int`, imported
only when that command runs, so `replica --help` stays fast and light.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from mapping.errors import ReplicaError

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("server.commands.serve", "run the REST API, the operator UI and the control loop"),
    "robot-sim": ("server.commands.robot_sim", "simulate arms behind Zenoh (a robot-side peer)"),
    "users": ("server.commands.users", "add, list, remove accounts and set their roles"),
    "record": ("server.commands.record", "record an episode on a running server"),
    "export": ("server.commands.export", "export recorded episodes (LeRobot v3)"),
    "replay": ("server.commands.replay", "replay a recorded arm's path on the twin or a real arm"),
    "controller": ("server.commands.controller", "run the control loop of a cell as a Zenoh node"),
}

# bench suite -> (module, one-line help)
BENCHES: dict[str, tuple[str, str]] = {
    "mapping": ("server.bench.mapping", "fit/eval accuracy and speed on the paper's protocols"),
    "api": ("server.bench.api", "REST latency and throughput against a live server"),
    "replicate": ("server.bench.replicate", "Experiment 1 replayed in the twin, per method"),
    "zenoh": ("server.bench.zenoh", "command-to-state round trip over Zenoh"),
    "capture": ("server.bench.capture", "AprilTag detection time and keypoint accuracy"),
    "ui": ("server.bench.ui", "control loop rate with browsers on the operator UI"),
    "record": ("server.bench.record", "recording at 500 Hz with 1 + 3 arms: drops, misses, bytes"),
    "load": ("server.bench.load", "serve + controller under web load: misses, PUT, WS, e-stop"),
}


def _add_lazy(sub: argparse._SubParsersAction, name: str, module: str, help_: str) -> None:
    parser = sub.add_parser(name, help=help_, description=help_)
    # Flags are added only for the command actually run (see build_parser), keeping
    # `replica --help` cheap; `replica <cmd> --help` imports that one module.
    parser.set_defaults(_module=module)


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="replica",
        description="replica: teleoperation server for real-time motion replication.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        if argv[:1] == [name]:
            p = sub.add_parser(name, help=help_, description=help_)
            importlib.import_module(module).configure(p)
            p.set_defaults(_module=module)
        else:
            _add_lazy(sub, name, module, help_)
    bench = sub.add_parser("bench", help="run a benchmark suite", description="benchmarks")
    bench_sub = bench.add_subparsers(dest="suite", metavar="SUITE")
    for name, (module, help_) in BENCHES.items():
        if list(argv[:2]) == ["bench", name]:
            p = bench_sub.add_parser(name, help=help_, description=help_)
            importlib.import_module(module).configure(p)
            p.set_defaults(_module=module)
        else:
            _add_lazy(bench_sub, name, module, help_)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    module = getattr(args, "_module", None)
    if module is None:
        parser.print_help()
        return 0 if not argv else 2
    try:
        return int(importlib.import_module(module).run(args) or 0)
    except ReplicaError as exc:
        print(f"replica: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
