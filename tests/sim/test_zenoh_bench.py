"""`replica bench zenoh` runs end to end (short) and writes the documented JSON keys.
Its numbers are checked against the targets by the benchmark itself, not here."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_zenoh_writes_its_json(tmp_path):
    out = tmp_path / "zenoh.json"
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "server.cli", "bench", "zenoh"),
            *("--duration", "1.5", "--warmup", "0.3", "--json", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "p99 ms" in proc.stdout
    doc = json.loads(out.read_text())
    for key in (
        "round_trip_ms_p50",
        "round_trip_ms_p99",
        "messages_sent",
        "messages_lost",
        "rate_hz",
        "arms",
        "duration_s",
        "cpu_percent_bench",
        "cpu_percent_robot_sim",
    ):
        assert key in doc, key
    assert doc["suite"] == "zenoh" and doc["arms"] == 2
    assert doc["messages_sent"] > 0.5 * 2 * 500 * 1.5  # two arms at ~500 Hz
    assert doc["round_trips"] > 0 and 0 < doc["round_trip_ms_p50"] <= doc["round_trip_ms_p99"]
    assert doc["duration_s"] >= 1.5
