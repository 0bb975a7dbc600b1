"""`replica bench capture` end to end on one layout (slow: renders the twin several times)."""

from __future__ import annotations

import json

import pytest

from server.cli import main


@pytest.mark.slow
def test_bench_capture_writes_the_contract_keys(tmp_path, capsys):
    out = tmp_path / "capture.json"
    assert (
        main(
            [
                "bench",
                "capture",
                "--layouts",
                "1",
                "--repeats",
                "1",
                "--error-resolutions",
                "1280x960",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    assert "frame ms" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["suite"] == "capture"
    assert set(doc["frame_ms"]) == {"640x480", "1280x960"}
    assert doc["error_mm_median"] <= 5.0
    assert doc["error_mm_max"] >= doc["error_mm_median"]


def test_bench_capture_refuses_bad_arguments():
    assert main(["bench", "capture", "--layouts", "0"]) == 2
    assert main(["bench", "capture", "--error-resolutions", "big"]) == 2
