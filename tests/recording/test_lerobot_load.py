"""The LeRobot v3 export loaded by the `lerobot` package itself (`pytest -m lerobot`, run by
scripts/lerobot.sh: lerobot needs Python >= 3.12 and torch, so it lives in a venv of its own,
named by REPLICA_LEROBOT_PYTHON)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from server.cli import main

pytestmark = pytest.mark.lerobot

LOAD = r"""
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/replica-export", root=sys.argv[1], video_backend="pyav")
items = [ds[i] for i in (0, len(ds) // 2, len(ds) - 1)]
print(json.dumps({
    "len": len(ds),
    "episodes": ds.num_episodes,
    "fps": ds.fps,
    "keys": sorted(items[0]),
    "state": [it["observation.state"].tolist() for it in items],
    "action_shape": list(items[0]["action"].shape),
    "image_shape": list(items[0]["observation.images.front"].shape),
    "task": items[0]["task"],
    "frame_index": [int(it["frame_index"]) for it in items],
}))
"""


def test_lerobot_loads_the_export_frame_for_frame(episode_file, tmp_path, capsys):
    python = os.environ.get("REPLICA_LEROBOT_PYTHON")
    assert python, "REPLICA_LEROBOT_PYTHON must name a python with lerobot (scripts/lerobot.sh)"
    out = tmp_path / "ds"
    args = ["export", "lerobot", str(episode_file), "--robot", "right_arm", "--fps", "30"]
    assert main([*args, "--image-size", "160x120", str(out)]) == 0
    frames = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"]
    run = subprocess.run(
        [python, "-c", LOAD, str(out)], capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["len"] == frames and got["episodes"] == 1 and got["fps"] == 30
    assert {"observation.state", "action", "observation.images.front", "timestamp"} <= set(
        got["keys"]
    )
    assert got["image_shape"] == [3, 120, 160]  # channels first, as lerobot hands images out
    assert got["task"] == "draw a circle"
    n = frames
    assert got["frame_index"] == [0, n // 2, n - 1]
    # The rows lerobot reads are the rows we wrote.
    table = pq.read_table(Path(out) / "data/chunk-000/file-000.parquet")
    state = np.array(table["observation.state"].to_pylist())
    assert np.allclose(got["state"], state[[0, n // 2, n - 1]], atol=1e-6)
