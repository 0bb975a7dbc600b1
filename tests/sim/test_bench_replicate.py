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
    assert main(["bench", "replicate", "--methods", "tadiff", "--json", str(out)]) == 0
    r = json.loads(out.read_text())["methods"]["tadiff"]
    # Timing targets are the benchmark's to report; here: it ran and settled in real time.
    assert r["loop_rate_hz"] > 100
    assert max(r["settled_tracking_error_mm"]) < 2.0
