"""`validate_v3(root)`: check a folder against the LeRobotDataset v3.0 layout.

Written from the format's description (LeRobot's `info.json` keys, path templates, the
episodes table's columns), independent of the exporter's code paths: it reads only what is on
disk. Returns the problems found (empty: valid); each names the file and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

INFO_KEYS = (
    "codebase_version",
    "robot_type",
    "total_episodes",
    "total_frames",
    "total_tasks",
    "chunks_size",
    "fps",
    "splits",
    "data_path",
    "video_path",
    "features",
)
REQUIRED_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)
STAT_KEYS = ("min", "max", "mean", "std", "count")


def _video_frames(path: Path) -> int:
    import av

    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def validate_v3(root: Path) -> list[str]:
    import pyarrow.parquet as pq

    root = Path(root)
    problems: list[str] = []
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        return [f"{info_path}: missing"]
    try:
        info: dict[str, Any] = json.loads(info_path.read_text())
    except ValueError as exc:
        return [f"{info_path}: not JSON ({exc})"]
    for key in INFO_KEYS:
        if key not in info:
            problems.append(f"meta/info.json: no '{key}'")
    if problems:
        return problems
    if info["codebase_version"] != "v3.0":
        problems.append(f"meta/info.json: codebase_version is {info['codebase_version']!r}")
    fps = info["fps"]
    features: dict[str, Any] = info["features"]
    for key in REQUIRED_FEATURES:
        if key not in features:
            problems.append(f"meta/info.json: feature '{key}' missing")
    for key, ft in features.items():
        if not {"dtype", "shape"} <= set(ft):
            problems.append(f"meta/info.json: feature '{key}' lacks dtype or shape")

    # Episodes metadata.
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not ep_files:
        return [*problems, "meta/episodes/chunk-*/file-*.parquet: missing"]
    episodes = [row for f in ep_files for row in pq.read_table(f).to_pylist()]
    lacking = [c for c in EPISODE_COLUMNS if episodes and c not in episodes[0]]
    if lacking:
        return [*problems, f"meta/episodes: columns {lacking} missing"]
    if len(episodes) != info["total_episodes"]:
        problems.append(
            f"meta/episodes: {len(episodes)} episodes, info.json says {info['total_episodes']}"
        )
    if [e["episode_index"] for e in episodes] != list(range(len(episodes))):
        problems.append("meta/episodes: episode_index is not 0..N-1 in order")

    # Tasks.
    tasks_path = root / "meta" / "tasks.parquet"
    if not tasks_path.is_file():
        problems.append("meta/tasks.parquet: missing")
        tasks: dict[int, str] = {}
    else:
        t = pq.read_table(tasks_path).to_pydict()
        if "task_index" not in t or "task" not in t:
            problems.append("meta/tasks.parquet: needs 'task' and 'task_index'")
            tasks = {}
        else:
            tasks = dict(zip(t["task_index"], t["task"], strict=True))
        if len(tasks) != info["total_tasks"]:
            problems.append(
                f"meta/tasks.parquet: {len(tasks)} tasks, info says {info['total_tasks']}"
            )

    # Frames.
    data_files = sorted(root.glob("data/chunk-*/file-*.parquet"))
    if not data_files:
        return [*problems, "data/chunk-*/file-*.parquet: missing"]
    tables = [pq.read_table(f) for f in data_files]
    cols = set(tables[0].column_names)
    absent = [k for k, ft in features.items() if ft["dtype"] not in ("video", "image")]
    absent = [k for k in absent if k not in cols]
    if absent:
        return [*problems, f"data: features {absent} have no column"]
    data = {k: np.concatenate([np.asarray(t[k].to_pylist()) for t in tables]) for k in cols}
    n = len(data["index"])
    if n != info["total_frames"]:
        problems.append(f"data: {n} rows, info.json says total_frames {info['total_frames']}")
    for key, ft in features.items():
        if ft["dtype"] in ("video", "image") or key not in data:
            continue
        shape = tuple(ft["shape"])
        got = data[key].shape[1:] or (1,)
        if got != shape:
            problems.append(f"data: '{key}' has shape {got}, info.json says {shape}")
        if ft["dtype"].startswith("float") and not np.isfinite(data[key]).all():
            problems.append(f"data: '{key}' has non-finite values")
    if not np.array_equal(data["index"], np.arange(n)):
        problems.append("data: 'index' is not 0..total_frames-1")
    for e in episodes:
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        if hi - lo != e["length"]:
            problems.append(f"episode {e['episode_index']}: to - from != length")
            continue
        rows = slice(lo, hi)
        if not (data["episode_index"][rows] == e["episode_index"]).all():
            problems.append(f"episode {e['episode_index']}: rows carry another episode_index")
        if not np.array_equal(data["frame_index"][rows], np.arange(e["length"])):
            problems.append(f"episode {e['episode_index']}: frame_index is not 0..length-1")
        ts = data["timestamp"][rows]
        if not np.allclose(ts, np.arange(e["length"]) / fps, atol=1e-4):
            problems.append(f"episode {e['episode_index']}: timestamps are not frame_index / fps")
        for ti in set(data["task_index"][rows].tolist()):
            if ti not in tasks:
                problems.append(f"episode {e['episode_index']}: task_index {ti} not in tasks")
    if sum(e["length"] for e in episodes) != n:
        problems.append("meta/episodes: lengths do not add up to the rows of data/")

    # Videos: one frame per row, at the dataset's fps.
    for key, ft in features.items():
        if ft["dtype"] != "video":
            continue
        for col in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            if f"videos/{key}/{col}" not in episodes[0]:
                problems.append(f"meta/episodes: column 'videos/{key}/{col}' missing")
        files = sorted((root / "videos" / key).glob("chunk-*/file-*.mp4"))
        if not files:
            problems.append(f"videos/{key}: no mp4 file")
            continue
        frames = sum(_video_frames(f) for f in files)
        if frames != n:
            problems.append(f"videos/{key}: {frames} frames for {n} rows")
        for e in episodes:
            span = e.get(f"videos/{key}/to_timestamp", 0) - e.get(f"videos/{key}/from_timestamp", 0)
            if abs(span - e["length"] / fps) > 1e-6:
                problems.append(f"episode {e['episode_index']}: video span {span} s != length/fps")

    # Statistics.
    stats_path = root / "meta" / "stats.json"
    if not stats_path.is_file():
        problems.append("meta/stats.json: missing")
    else:
        stats = json.loads(stats_path.read_text())
        for key in features:
            if key not in stats:
                problems.append(f"meta/stats.json: no statistics for '{key}'")
                continue
            missing = [s for s in STAT_KEYS if s not in stats[key]]
            if missing:
                problems.append(f"meta/stats.json: '{key}' lacks {missing}")
    return problems
