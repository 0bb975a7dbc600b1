"""`replica bench record` runs end to end (short phases) and reports what the issue asks."""

import json

import pytest

from server.cli import main


@pytest.mark.parametrize(
    "layout",
    [
        pytest.param("--in-process", id="in-process"),
        # serve + its controller process + a WebSocket streamer: ~1.5 min on 2 cores
        pytest.param("", id="served", marks=pytest.mark.slow),
    ],
)
def test_bench_record_short_run(tmp_path, capsys, layout):
    out = tmp_path / "record.json"
    args = ["bench", "record", "--seconds", "1.5", "--warmup", "0.5", "--followers", "1"]
    args += [layout] if layout else []
    assert main([*args, "--json", str(out)]) == 0
    assert "missed:" in capsys.readouterr().out
    got = json.loads(out.read_text())
    summary = got["summary"]
    assert summary["arms"] == 2 and summary["dropped"] == 0
    assert summary["mcap_bytes_per_s"] > 0 and summary["export_frames"] > 30
    phases = got["phases"]
    assert [p["recording"] for p in phases] == ["off", "on"]
    on = phases[1]
    assert on["frames"] >= 0.99 * on["ticks"]
