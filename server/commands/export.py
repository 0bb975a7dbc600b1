"""`replica export lerobot EPISODES --robot NAME --fps 30 OUT/`: recorded episodes as a
LeRobotDataset v3.0 folder for one robot (see server/recording/lerobot.py for the features).

EPISODES: recording ids (files in `--data-dir`/recordings) or .mcap paths. Prints one JSON
line with what was written, after checking the folder with the v3 layout validator.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _options() -> argparse.ArgumentParser:
    # Parsed on their own with parse_intermixed_args, so that options may sit between the
    # episodes and OUT (`EPISODES --robot R --fps 30 OUT/`), which subcommands cannot do.
    p = argparse.ArgumentParser(prog="replica export lerobot", add_help=False)
    add = p.add_argument
    add("episodes", nargs="+", help="recording ids or .mcap files")
    add("out", type=Path, help="output folder (must be empty or absent)")
    add("--robot", required=True, help="the arm whose dataset to write (primary or follower)")
    add("--fps", type=int, default=30, help="frames per second (default 30)")
    add("--data-dir", type=Path, default=Path("data"), help="replica's data folder")
    add("--camera", action="append", help="twin camera to render (default <robot>/front)")
    add("--image-size", default="320x240", help="WIDTHxHEIGHT of the videos (default 320x240)")
    add("--no-videos", action="store_true", help="write no videos (no rendering)")
    add("--overwrite", action="store_true", help="replace a non-empty output folder")
    return p


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("format", choices=["lerobot"], help="dataset format (LeRobot v3.0)")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="EPISODES... OUT and options")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _options().format_help()


def _size(text: str) -> tuple[int, int]:
    from server.errors import InvalidInputError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InvalidInputError(f"image-size: {text!r} is not WIDTHxHEIGHT") from None
    if not (16 <= w <= 1920 and 16 <= h <= 1080) or w % 2 or h % 2:
        raise InvalidInputError(f"image-size: {text!r} must be even, 16..1920 x 16..1080")
    return w, h


def run(ns: argparse.Namespace) -> int:
    from sim.capture.twin import ensure_gl_backend

    args = _options().parse_intermixed_args(ns.rest)

    ensure_gl_backend()
    from server.errors import InvalidInputError
    from server.recording.files import episode_paths
    from server.recording.lerobot import export_lerobot
    from server.recording.lerobot_check import validate_v3

    size = _size(args.image_size)
    result = export_lerobot(
        episode_paths(args.episodes, args.data_dir),
        args.robot,
        args.out,
        fps=args.fps,
        cameras=args.camera,
        image_size=size,
        videos=not args.no_videos,
        overwrite=args.overwrite,
        progress=lambda msg: print(f"export: {msg}", file=sys.stderr),
    )
    problems = validate_v3(result.out)
    if problems:
        raise InvalidInputError("export: the dataset fails the v3 check: " + "; ".join(problems))
    print(
        json.dumps(
            {
                "out": str(result.out),
                "robot": result.robot,
                "fps": result.fps,
                "episodes": len(result.episode_frames),
                "frames": result.total_frames,
                "cameras": list(result.cameras),
                "export_s": round(result.export_s, 3),
            }
        )
    )
    return 0
