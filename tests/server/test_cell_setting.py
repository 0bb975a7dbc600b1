"""The `cell` setting: --cell, REPLICA_CELL, a [cell] table in --config; GET /api/v1/cell;
`replica serve` stops on a bad cell file with one line (exit 2)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from server.commands.serve import settings_from_args
from server.settings import cell_of
from tests.server.conftest import api, make_settings
from tests.server.test_serve_args import parse

REPO = Path(__file__).resolve().parents[2]
THREE = REPO / "sim" / "cells" / "three_arms.toml"


def test_cell_from_flag_env_and_config_table(tmp_path, monkeypatch):
    monkeypatch.delenv("REPLICA_CELL", raising=False)
    assert cell_of(settings_from_args(parse())).name == "paper"
    assert cell_of(settings_from_args(parse("--cell", str(THREE)))).name == "three_arms"
    monkeypatch.setenv("REPLICA_CELL", str(THREE))
    assert cell_of(settings_from_args(parse())).names == ("primary", "ur3e_side", "ur5e_far")
    monkeypatch.delenv("REPLICA_CELL")
    cfg = tmp_path / "replica.toml"
    cfg.write_text(
        '[cell]\nname = "solo"\n[[cell.arms]]\nname = "lead"\nrole = "primary"\nmodel = "ur3e"\n'
    )
    cell = cell_of(settings_from_args(parse("--config", str(cfg))))
    assert cell.name == "solo" and cell.primary.model == "ur3e"


def test_serve_exits_2_with_one_line_on_a_bad_cell(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(THREE.read_text().replace('model = "ur3e"', 'model = "ur9"'))
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--cell", str(bad), "--no-ui",
         "--data-dir", str(tmp_path / "data"), "--port", "0"],
        capture_output=True, text=True, timeout=120, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("replica: error: cell file ")
    assert "arms[1] (ur3e_side).model: 'ur9' is unknown" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.anyio
async def test_get_cell_returns_arms_roles_models_frames_boxes(tmp_path):
    async with api(make_settings(tmp_path, cell=THREE)) as client:
        r = await client.get("/api/v1/cell")
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["name"] == "three_arms" and body["primary"] == "primary"
        assert body["followers"] == ["ur3e_side", "ur5e_far"]
        arms = {a["name"]: a for a in body["arms"]}
        side = arms["ur3e_side"]
        assert (side["model"], side["role"], side["namespace"]) == (
            "ur3e", "follower", "cell/ur3e_side"
        )  # fmt: skip
        np.testing.assert_allclose(side["base"]["wxyz"], [0.7071068, 0, 0, 0.7071068], atol=1e-6)
        assert side["box"] == {"lo": [0.15, 0.0, 0.88], "hi": [0.5, 0.6, 1.25]}
        assert arms["primary"]["box"] == {"lo": [0.2, -0.2, 0.85], "hi": [1.0, 0.8, 1.45]}
        assert set(arms["ur5e_far"]["keypoints"]) == {"red", "blue", "green", "yellow"}
        # The primary's box bounds the operator's targets.
        r = await client.put("/api/v1/teleop/primary-target", json={"position": [0.1, 0.3, 1.1]})
        assert r.status_code == 422 and "outside the workspace box" in r.text
        assert (await client.get("/api/v1/cell", headers={"Authorization": "x"})).status_code == 401
