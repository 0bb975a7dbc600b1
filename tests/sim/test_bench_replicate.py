"""`replica bench replicate` end to end, stepped faster than real time (short moves)."""

from __future__ import annotations

import json

import pytest

from server.cli import main


def test_replicate_bench_writes_json_and_png(tmp_path, capsys):
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    args = "bench replicate --fast --methods rdiff --move-s 1.5 --dwell-s 2.0 --targets 2"
    code = main([*args.split(), "--json", str(out), "--png", str(png)])
    assert code == 0
    assert "rdiff" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    r = doc["methods"]["rdiff"]
    for key in (
        "settled_error_mm",
        "settled_error_max_mm",
        "follower_speed_max_mps",
        "primary_speed_max_mps",
        "speed_ratio",
        "tracking_error_moving_mm",
        "tracking_error_moving_mm_no_feedforward",
        "loop_rate_hz",
        "tick_p99_ms",
        "deadline_miss_rate",
    ):
        assert key in r, key
    assert len(r["settled_error_mm"]) == 2
    # Settled on the mapped targets: what is left is the map's own fit error.
    assert r["settled_error_max_mm"] <= r["map_error_max_mm"] + 2.0
    assert max(r["settled_tracking_error_mm"]) < 2.0
    assert r["follower_speed_max_mps"] <= 0.25 * 1.05
    assert r["tracking_error_moving_mm"] < r["tracking_error_moving_mm_no_feedforward"]
    assert r["mujoco_warnings"] == {}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_replicate_bench_refuses_unknown_methods(capsys):
    assert main(["bench", "replicate", "--methods", "magic"]) == 2
    assert "--methods" in capsys.readouterr().err


@pytest.mark.slow
def test_replicate_bench_in_real_time(tmp_path):
    out = tmp_path / "r.json"
    args = ["bench", "replicate", "--methods", "tadiff", "--floor-s", "1", "--json", str(out)]
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["machine_floor"]["ticks"] > 250
    r = doc["methods"]["tadiff"]
    # Timing targets are the benchmark's to report; here: it ran and settled in real time.
    assert r["loop_rate_hz"] > 100
    assert max(r["settled_tracking_error_mm"]) < 2.0


def test_machine_floor_runs_the_loops_schedule():
    from server.bench.replicate import machine_floor

    floor = machine_floor(0.0003, 500.0, 0.4)
    # 0.4 s at 500 Hz: ~200 periods; skipped slots after a stall make it fewer, never more
    # (a loaded machine: fewer than 100 seen), and how many is the benchmark's question.
    assert 1 <= floor["ticks"] <= 201
    assert 0 <= floor["deadline_misses"] <= floor["ticks"]
    assert floor["deadline_miss_rate"] == floor["deadline_misses"] / floor["ticks"]
    assert floor["work_ms"] == pytest.approx(0.3)


def test_replicate_bench_refuses_a_bad_floor_duration(capsys):
    assert main(["bench", "replicate", "--floor-s", "-1"]) == 2
    assert "--floor-s" in capsys.readouterr().err


def test_followers_bench_scores_every_follower_and_times_the_parts(tmp_path, capsys):
    out = tmp_path / "f.json"
    args = (
        "bench replicate --fast --followers 2 --methods tadiff --move-s 2 --dwell-s 2 --targets 1"
    )
    assert main([*args.split(), "--json", str(out)]) == 0
    assert "1+2" in capsys.readouterr().out
    size = json.loads(out.read_text())["followers"]["2"]
    assert size["arms"] == 3
    assert set(size["settled_error_max_mm"]) == {"follower_1", "follower_2"}
    # Each follower settles on its own keypoint (its own map, its own place and rotation).
    assert size["worst_settled_error_mm"] < 5.0
    parts = size["profile_ms_per_tick"]
    assert {"read", "ik_fk", "maps", "ik_solve", "output", "step", "send", "backend_step"} | {
        "tick",
        "core_rest",
    } == set(parts)
    assert all(v > 0 for v in parts.values()), parts
    assert parts["tick"] >= parts["step"] >= max(parts["ik_solve"], parts["maps"])


def test_followers_bench_refuses_bad_counts(capsys):
    assert main(["bench", "replicate", "--followers", "0,16"]) == 2
    assert "--followers: need comma-separated counts in 1..15" in capsys.readouterr().err
