"""The cell file: the shipped cells load; every bad file gets an error naming arm and field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import sim
from sim.cell_file import CellFileError, load_cell, paper_cell_path, parse_cell, read_cell
from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M, EXP1_LEFT, EXP1_RIGHT, Box

ROOT = Path(__file__).resolve().parents[2]
THREE = ROOT / "sim" / "cells" / "three_arms.toml"

PRIMARY = """
[[arms]]
name = "lead"
role = "primary"
model = "ur5e"
"""


def _file(tmp_path: Path, text: str, name: str = "cell.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _load(tmp_path: Path, body: str, head: str = 'name = "t"\n') -> sim.CellConfig:
    return load_cell(_file(tmp_path, head + body))


def test_paper_cell_is_the_shipped_file() -> None:
    cell = load_cell(None)
    assert paper_cell_path().is_file()
    assert cell.name == "paper"
    assert cell.names == ("left_arm", "right_arm")
    assert cell.primary.name == "left_arm"
    left, right = cell.arms
    np.testing.assert_allclose(right.T_world_workspace[:3, 3], (0.0, 0.6, 0.0))
    np.testing.assert_allclose(left.T_world_base[:3, 3], (0.05, 0.30, 0.86))
    for name, p in EXP1_LEFT.items():
        np.testing.assert_allclose(left.keypoints[name], p)
    for name, p in EXP1_RIGHT.items():
        np.testing.assert_allclose(right.keypoints[name], p)
    assert left.box is None and left.box_or(DEFAULT_BOX_LO_M, DEFAULT_BOX_HI_M) == Box()
    assert sim.paper_cell().names == cell.names


def test_three_arms_example() -> None:
    cell = load_cell(THREE)
    assert [a.model for a in cell.arms] == ["ur5e", "ur3e", "ur5e"]
    assert [a.role for a in cell.arms] == ["primary", "follower", "follower"]
    side = cell.arm("ur3e_side")
    # Rotated 90 degrees about z: its workspace x is the world's y.
    np.testing.assert_allclose(side.T_world_base[:3, 0], (0.0, 1.0, 0.0), atol=1e-9)
    assert side.namespace == "cell/ur3e_side"
    assert cell.arm("ur5e_far").namespace == "ur5e_far"
    assert side.box == Box((0.15, 0.0, 0.88), (0.50, 0.60, 1.25))
    assert all(len(a.keypoints) == 4 for a in cell.arms)


def test_defaults_only_name_role_model(tmp_path: Path) -> None:
    cell = _load(tmp_path, PRIMARY)
    arm = cell.primary
    assert arm.gripper == "robotiq_2f_85" and arm.namespace == "lead" and arm.box is None
    np.testing.assert_allclose(arm.T_world_base[:3, 3], (0.05, 0.30, 0.86))


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (PRIMARY.replace('"ur5e"', '"ur7x"'), r"arms\[0\] \(lead\)\.model: 'ur7x' is unknown"),
        (
            PRIMARY.replace('"ur5e"', '"missing.urdf"'),
            r"arms\[0\] \(lead\)\.model: file .*missing.urdf' not found",
        ),
        (
            PRIMARY + 'joint_names = ["a", "b", "c", "d", "e", "f"]\n',
            r"arms\[0\] \(lead\): joint_names: \['a', 'b', 'c', 'd', 'e', 'f'\] are not joints",
        ),
        (
            PRIMARY + PRIMARY.replace("lead", "lead2"),
            r"exactly one primary arm \(role = 'primary'\) is needed, got 2 \(lead, lead2\)",
        ),
        (PRIMARY.replace("primary", "follower"), r"exactly one primary arm .* got 0"),
        (PRIMARY + PRIMARY.replace('"primary"', '"follower"'), r"arm name 'lead' is used twice"),
        (
            PRIMARY + "base = { position = [0, 0, 0], wxyz = [1, 1, 0, 0] }\n",
            r"arms\[0\] \(lead\)\.base\.wxyz: .* is not a proper rotation",
        ),
        (
            PRIMARY + "workspace = { rotation = [[1, 0, 0], [0, 1, 0], [0, 0, -1]] }\n",
            r"arms\[0\] \(lead\)\.workspace\.rotation: not a proper rotation",
        ),
        (
            PRIMARY + "home_q = [0, 0, 4.0, 0, 0, 0]\n",
            r"arms\[0\] \(lead\)\.home_q: elbow_joint = 4 rad is outside its joint limits",
        ),
        (
            PRIMARY + "home_q = [0, 0, 0]\n",
            r"arms\[0\] \(lead\)\.home_q: must be 6 finite numbers",
        ),
        (
            PRIMARY + "box = { lo = [3, 3, 3], hi = [3.5, 3.5, 3.5] }\n",
            r"arms\[0\] \(lead\)\.box: the ur5e cannot reach any of it .*corners out of reach: "
            r"\[3\.0, 3\.0, 3\.0\]",
        ),
        (
            PRIMARY + "box = { lo = [1, 0, 0], hi = [0, 1, 1] }\n",
            r"arms\[0\] \(lead\)\.box: lo must be below hi",
        ),
        (PRIMARY + 'gripper = "hand"\n', r"arms\[0\] \(lead\): gripper 'hand' is unknown"),
        (PRIMARY + "colour = 1\n", r"arms\[0\] \(lead\): unknown key 'colour'"),
        ('[[arms]]\nname = "x"\nrole = "primary"\n', r"arms\[0\] \(x\): model is missing"),
    ],
)
def test_bad_files_name_the_arm_and_field(tmp_path: Path, body: str, expected: str) -> None:
    with pytest.raises(CellFileError, match=expected):
        _load(tmp_path, body)


def test_arms_colliding_at_home(tmp_path: Path) -> None:
    # The second arm's base 0.1 m from the first's: their links overlap at home.
    other = """
[[arms]]
name = "close"
role = "follower"
model = "ur5e"
base = { position = [0.10, 0.30, 0.86] }
"""
    with pytest.raises(
        CellFileError, match=r"arms\[1\] \(close\)\.base: at home its links collide with arm lead"
    ):
        _load(tmp_path, PRIMARY + other)
    # 0.6 m apart (the paper's cell) they do not.
    _load(tmp_path, PRIMARY + other.replace("0.10, 0.30", "0.05, 0.90"))


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(CellFileError, match=r"cell: file .*nope.toml' does not exist"):
        load_cell(tmp_path / "nope.toml")
    with pytest.raises(CellFileError, match="not valid TOML"):
        _load(tmp_path, "[[arms]\n")
    with pytest.raises(CellFileError, match="name is missing"):
        parse_cell(PRIMARY)


def test_user_urdf_model(tmp_path: Path) -> None:
    import airo_models

    urdf = Path(airo_models.get_urdf_path("ur5e"))
    text = f"""
[[arms]]
name = "mine"
role = "primary"
model = "{urdf}"
tcp_frame = "tool0"
gripper = "none"
joint_names = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
               "wrist_2_joint", "wrist_3_joint"]
home_q = [-0.245, -1.466, 1.583, -1.687, -1.571, -1.816]
"""
    cell = _load(tmp_path, text)
    assert cell.primary.model_path == urdf and cell.primary.gripper == "none"
    model = sim.build_model(cell)
    assert model.site("mine/tcp").id >= 0
    bad = text.replace('tcp_frame = "tool0"', 'tcp_frame = "flange9"')
    with pytest.raises(CellFileError, match=r"arms\[0\] \(mine\): tcp_frame: 'flange9' is not"):
        _load(tmp_path, bad)


def test_read_cell_skips_model_checks(tmp_path: Path) -> None:
    path = _file(tmp_path, 'name = "t"\n' + PRIMARY + "home_q = [0, 0, 4.0, 0, 0, 0]\n")
    assert read_cell(path).primary.home_q[2] == 4.0
