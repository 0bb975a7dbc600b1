"""`replica bench mapping` on a few environments: layout of the JSON, failures counted."""

from __future__ import annotations

import json

import numpy as np

from server.bench import mapping_protocols
from server.cli import main

KEYS = (
    "success_rate",
    "error_mean_mm",
    "error_max_mm",
    "iterations_mean",
    "max_gradient_median",
    "max_gradient_max",
    "min_det",
    "fold_rate",
    "fit_ms_median",
    "eval_us_median",
    "batch_points_per_s",
    "gradient_ratio_median",
    "gradient_ratio_max",
    "lipschitz_lower_bound_median",
    "fit_ms_p95",
    "fit_ms_median_by_k",
    "fit_ms_median_k_le_8",
    "n_failed",
)


def test_protocol_registry():
    for name in ("sim1", "sim2", "exp1", "exp1_reverse", "exp2", "exp2_reverse"):
        assert name in mapping_protocols.PROTOCOLS
    envs = mapping_protocols.PROTOCOLS["sim2"].make(0)
    assert len(envs) == 100
    again = mapping_protocols.PROTOCOLS["sim2"].make(0)
    np.testing.assert_array_equal(envs[7].src, again[7].src)
    sim1 = mapping_protocols.PROTOCOLS["sim1"].make(0)
    assert len(sim1) == 3 and sim1[0].src.shape == (108, 3)
    exp1 = mapping_protocols.PROTOCOLS["exp1_reverse"].make(0)[0]
    np.testing.assert_array_equal(exp1.src, mapping_protocols.EXP1_RIGHT)


def test_bench_writes_the_issue_layout(tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = main(
        [
            "bench",
            "mapping",
            "--protocols",
            "exp1_reverse,sim2",
            "--methods",
            "diff,tadiff,tps,tadiff:paper-twist",
            "--envs",
            "2",
            "--no-speed",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "beside the paper" in text
    doc = json.loads(out.read_text())
    for proto in ("exp1_reverse", "sim2"):
        for method in ("diff", "tadiff", "tps", "tadiff:paper-twist"):
            row = doc["protocols"][proto][method]
            for key in KEYS:
                assert key in row, (proto, method, key)
    # coplanar source keypoints: the thin-plate spline fails, counted, not crashed
    tps = doc["protocols"]["exp1_reverse"]["tps"]
    assert tps["n_failed"] == 1 and tps["success_rate"] == 0.0
    assert doc["protocols"]["sim2"]["tadiff"]["success_rate"] == 1.0
    assert doc["paper"]["sim2"]["success_rate"]["tadiff"] == 1.0
    # fit times per keypoint count (sim2 has K = 4 only; exp1_reverse too)
    row = doc["protocols"]["sim2"]["tadiff"]
    assert list(row["fit_ms_median_by_k"]) == ["4"]
    assert row["fit_ms_median_k_le_8"] == row["fit_ms_median_by_k"]["4"]
    assert all(r["keypoints"] == 4 for r in row["per_env"])


def test_bench_rejects_unknown_names(capsys):
    assert main(["bench", "mapping", "--methods", "nope"]) == 2
    assert "nope" in capsys.readouterr().err
