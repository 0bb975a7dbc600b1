"""`replica replay EPISODE --robot NAME`: drive the twin (default) or a real arm
(`--backend zenoh`) along a recorded arm's joint path and report how closely its TCP follows
the recorded one (see server/recording/replay.py).

    replica replay 3 --robot right_arm                                     # the twin
    replica replay 3 --robot right_arm --backend zenoh --zenoh-connect tcp/10.0.0.2:7447

EPISODE: a recording id (its file in `--data-dir`/recordings) or an .mcap path. With
`--backend zenoh` the arm is the cell's (`--cell`, `--config`, `REPLICA_*`: the settings of
`replica serve`), its limits the loop's (`control.*`): an approach move to the recorded
start at `control.max_joint_speed_rps`, then the recorded ticks; a command every loop period
(the robot side's watchdog stays fed); Ctrl-C or any error stops the arm (zero velocity).
Refused (exit 2, one line) when the episode's arm is not the cell's, a recorded pose lies
outside the arm's box, reach or joint limits, or the backend faults. Prints one JSON line:
ticks, duration, the TCP path error [mm] (max, mean, p99) and, on a robot, the approach.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("episode", help="recording id or .mcap file")
    add("--robot", required=True, help="the recorded arm to replay")
    add("--data-dir", type=Path, default=Path("data"), help="replica's data folder")
    add("--realtime", action="store_true", help="pace the ticks as recorded (default: fast)")
    add(
        "--max-joint-speed-rps",
        type=float,
        default=2.0,
        help="twin only: joint speed bound [rad/s] (default 2.0, the loop's hard bound)",
    )
    add("--backend", choices=["twin", "zenoh"], default="twin", help="where to replay")
    add("--cell", type=Path, metavar="FILE", help="zenoh: the cell (default: the settings')")
    add("--config", type=Path, help="zenoh: TOML settings file (as `replica serve`)")
    add("--zenoh-connect", action="append", metavar="EP", help="Zenoh endpoint to connect to")
    add("--zenoh-listen", action="append", metavar="EP", help="Zenoh endpoint to listen on")


def run(args: argparse.Namespace) -> int:
    from server.errors import InvalidInputError
    from server.recording.files import episode_path
    from server.recording.lerobot import cell_from_dict
    from server.recording.reader import load_episode
    from server.recording.replay import replay

    if not 0 < args.max_joint_speed_rps <= 3.2:
        raise InvalidInputError("max-joint-speed-rps: must lie in (0, 3.2] rad/s")
    episode = load_episode(episode_path(args.episode, args.data_dir))
    cell_json = episode.attachments.get("cell.json")
    if cell_json is None:
        raise InvalidInputError("episode: it has no cell.json attachment to build the twin from")
    if args.backend == "zenoh":
        return _on_robot(args, episode, json.loads(cell_json))
    result = replay(
        episode,
        args.robot,
        cell_from_dict(json.loads(cell_json)),
        max_joint_speed_rps=args.max_joint_speed_rps,
        realtime=args.realtime,
    )
    print(
        json.dumps(
            {
                "robot": result.robot,
                "ticks": result.ticks,
                "duration_s": round(result.duration_s, 3),
                "wall_s": round(result.wall_s, 3),
                "max_error_mm": round(result.max_error_m * 1e3, 3),
                "mean_error_mm": round(result.mean_error_m * 1e3, 3),
                "p99_error_mm": round(result.p99_error_m * 1e3, 3),
            }
        )
    )
    return 0


def _on_robot(args: argparse.Namespace, episode: Any, recorded_cell: dict[str, Any]) -> int:
    from pydantic import ValidationError

    from server.backends import zenoh_config
    from server.errors import SettingsError
    from server.recording.replay import replay_on_robot
    from server.runtime import cell_for, cell_from_file, loop_config
    from server.settings import load_settings
    from sim.zenoh_backend import ZenohBackend

    zenoh = {"connect": args.zenoh_connect, "listen": args.zenoh_listen}
    overrides: dict[str, Any] = {"config": args.config, "backend": "zenoh"}
    zenoh = {k: v for k, v in zenoh.items() if v is not None}
    if zenoh:
        overrides["zenoh"] = zenoh
    try:
        settings = load_settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "settings"
        raise SettingsError(f"{where}: {first.get('msg')}") from None
    cell = cell_from_file(args.cell) if args.cell is not None else cell_for(settings)
    if args.robot not in cell.names:
        raise SettingsError(f"robot: {args.robot!r} is not an arm of the cell {list(cell.names)}")
    backend = ZenohBackend((args.robot,), zenoh_config(settings.zenoh).for_cell(cell))
    try:
        result = replay_on_robot(
            episode,
            args.robot,
            recorded_cell,
            cell,
            backend,
            loop_config(settings, sched_fifo_priority=settings.controller.sched_fifo_priority),
        )
    finally:
        backend.close()  # zero velocity to the arm first
    print(
        json.dumps(
            {
                "robot": result.robot,
                "backend": "zenoh",
                "ticks": result.ticks,
                "duration_s": round(result.duration_s, 3),
                "wall_s": round(result.wall_s, 3),
                "approach_s": round(result.approach_s, 3),
                "approach_peak_rps": round(result.approach_peak_rps, 4),
                "approach_bound_rps": result.approach_bound_rps,
                "max_error_mm": round(result.max_error_m * 1e3, 3),
                "mean_error_mm": round(result.mean_error_m * 1e3, 3),
                "p99_error_mm": round(result.p99_error_m * 1e3, 3),
            }
        )
    )
    return 0
