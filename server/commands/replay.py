"""`replica replay EPISODE --robot NAME`: drive the twin along a recorded arm's joint path and
report how closely its TCP follows the recorded one (see server/recording/replay.py).

EPISODE: a recording id (its file in `--data-dir`/recordings) or an .mcap path. Prints one
JSON line: ticks, duration, and the TCP path error [mm] (max, mean, p99).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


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
        help="joint speed bound of the replay [rad/s] (default 2.0, the loop's hard bound)",
    )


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
