"""`replica bench zenoh --via-bridge` runs end to end (short): both paths in one run, with the
documented keys. The numbers are judged by the benchmark (`meets_target`), not here."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.interop


def test_bench_zenoh_via_bridge_reports_both_paths(tmp_path):
    out = tmp_path / "zenoh.json"
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "server.cli", "bench", "zenoh", "--via-bridge"),
            *("--duration", "3", "--warmup", "0.5", "--json", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "zenoh -> bridge -> DDS driver" in proc.stdout, proc.stdout
    doc = json.loads(out.read_text())
    direct, bridge = doc, doc["via_bridge"]
    for res in (direct, bridge):
        assert res["arms"] == 2 and res["duration_s"] >= 3
        assert res["messages_sent"] > 0.5 * 2 * 500 * 3  # two arms at ~500 Hz
        assert 0 < res["round_trip_ms_p50"] <= res["round_trip_ms_p99"]
        assert res["round_trips"] > 0.5 * res["messages_sent"]
    assert bridge["target_round_trip_ms_p99"] == 3.0
    # Every command sent went through the bridge to DDS and was decoded there.
    assert bridge["commands_lost"] == 0 and bridge["commands_decoded_not_sent"] >= 0
    for key in ("cpu_percent_bench", "cpu_percent_bridge", "cpu_percent_driver"):
        assert bridge[key] > 0, key
