"""LeRobot v3 export of a recorded episode, checked by the v3 validator; replay on the twin."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from server.cli import main
from server.recording import load_episode
from server.recording.lerobot import cell_from_dict, frame_times
from server.recording.lerobot_check import validate_v3
from server.recording.replay import replay


def _video_frames(path) -> int:
    import av

    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def test_export_lerobot_v3_one_row_per_frame_and_a_video_frame_each(episode_file, tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["export", "lerobot", str(episode_file), "--robot", "right_arm", "--fps", "30"]
    assert main([*args, "--image-size", "160x120", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    ep = load_episode(episode_file)
    n = int(np.floor(ep.duration_s * 30 + 1e-9)) + 1
    assert summary["frames"] == n == len(frame_times(ep, 30))
    assert validate_v3(out) == []

    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert info["total_frames"] == n and info["total_episodes"] == 1
    assert info["features"]["observation.images.front"]["shape"] == [120, 160, 3]
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert table.num_rows == n
    video = out / "videos/observation.images.front/chunk-000/file-000.mp4"
    assert _video_frames(video) == n

    # Rows hold the recorded ticks: frame k is the last tick at or before k / fps.
    state = np.array(table["observation.state"].to_pylist())
    t = ep.t_s - ep.t_s[0]
    for k in (0, n // 2, n - 1):
        tick = np.searchsorted(t, k / 30 + 1e-9, side="right") - 1
        assert np.allclose(state[k, :6], ep.arms["right_arm"].q[tick], atol=1e-6)
    target = np.array(table["observation.target_pose"].to_pylist())
    assert np.ptp(target[:, :3], axis=0).max() > 0.02  # the follower's mapped circle
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0], "task": ["draw a circle"]}


def test_two_episodes_and_the_primary(episode_file, tmp_path):
    out = tmp_path / "ds2"
    args = ["export", "lerobot", str(episode_file), str(episode_file), "--robot", "left_arm"]
    assert main([*args, "--fps", "10", "--no-videos", str(out)]) == 0
    assert validate_v3(out) == []
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == [0, 1]
    assert eps[1]["dataset_from_index"] == eps[0]["length"]
    # A non-empty folder is not overwritten unless asked.
    assert main([*args, str(out)]) == 2


def test_the_validator_finds_broken_datasets(episode_file, tmp_path):
    good = tmp_path / "good"
    assert (
        main(
            [
                "export",
                "lerobot",
                str(episode_file),
                "--robot",
                "right_arm",
                "--no-videos",
                str(good),
            ]
        )
        == 0
    )
    broken = tmp_path / "broken"
    shutil.copytree(good, broken)
    info = json.loads((broken / "meta/info.json").read_text())
    info["total_frames"] += 1
    info["codebase_version"] = "v2.1"
    (broken / "meta/info.json").write_text(json.dumps(info))
    problems = validate_v3(broken)
    assert any("total_frames" in p for p in problems)
    assert any("codebase_version" in p for p in problems)
    (broken / "meta/stats.json").unlink()
    assert any("stats.json" in p for p in validate_v3(broken))


def test_export_errors_exit_2_with_one_line(episode_file, tmp_path, capsys):
    base = ["export", "lerobot", str(episode_file), str(tmp_path / "x")]
    assert main([*base, "--robot", "nope"]) == 2
    assert main([*base, "--robot", "right_arm", "--fps", "0"]) == 2
    assert main([*base, "--robot", "right_arm", "--camera", "nocam"]) == 2
    assert main(["export", "lerobot", "42", str(tmp_path / "y"), "--robot", "right_arm"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("replica: error: ") for line in err), err


@pytest.mark.parametrize("robot", ["right_arm", "left_arm"])
def test_replay_reproduces_the_recorded_path_within_5_mm(episode_file, robot):
    ep = load_episode(episode_file)
    cell = cell_from_dict(json.loads(ep.attachments["cell.json"]))
    res = replay(ep, robot, cell)
    # Every tick with the arm's joint state (a tick the backend could not read has none).
    with_state = int(np.isfinite(ep.arms[robot].q).all(axis=1).sum())
    assert res.ticks == with_state >= 0.99 * ep.frames, (res.ticks, with_state, ep.frames)
    assert np.ptp(res.recorded_m, axis=0).max() > 0.05  # it moved
    assert res.max_error_m < 0.005, res.max_error_m
    print(f"{robot}: replay error max {res.max_error_m * 1e3:.2f} mm, mean "
          f"{res.mean_error_m * 1e3:.2f} mm over {res.ticks} ticks")  # fmt: skip


def test_replay_cli(episode_file, capsys):
    assert main(["replay", str(episode_file), "--robot", "right_arm"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["max_error_mm"] < 5.0
    assert main(["replay", str(episode_file), "--robot", "ghost"]) == 2
