import json
import subprocess
import sys

from tests.server.conftest import REPO


def test_bench_api_prints_a_table_and_writes_the_named_keys(tmp_path):
    out = tmp_path / "api.json"
    args = ["--requests", "30", "--duration-s", "0.5", "--batch", "50", "--fit-repeats", "1"]
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "bench", "api", "--no-loop", *args,
         "--methods", "rdiff", "tadiff", "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "evaluate_p50_ms" in proc.stdout and "fit_ms[tadiff]" in proc.stdout
    doc = json.loads(out.read_text())
    for key in (
        "evaluate_p50_ms",
        "evaluate_p99_ms",
        "evaluations_per_s",
        "evaluate_p99_during_fit_ms",
        "fit_ms",
    ):
        assert key in doc
    assert doc["evaluate_p50_ms"] > 0 and doc["evaluations_per_s"] > 0
    assert set(doc["fit_ms"]) == {"rdiff", "tadiff"} and doc["fit_ms"]["rdiff"] > 0
    assert doc["details"]["during_fit_samples"] > 0
