"""The twin: names of the contract, frames, keyframe, and a clean 1 s of physics."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim import ArmConfig, CellConfig, SimError, build_model, build_spec, paper_cell
from sim.config import DOWN_WXYZ, EXP1_LEFT, EXP1_RIGHT, HOME_TCP_M, UR_JOINTS, arm_at
from sim.poses import mat_to_wxyz, quat_angle_wxyz


def test_paper_cell_layout(cell):
    assert cell.primary.name == "left_arm"
    assert [a.name for a in cell.followers] == ["right_arm"]
    offset = cell.arms[1].T_world_base[:3, 3] - cell.arms[0].T_world_base[:3, 3]
    np.testing.assert_allclose(offset, [0.0, 0.6, 0.0])
    np.testing.assert_allclose(
        cell.arms[1].T_world_workspace[:3, 3] - cell.arms[0].T_world_workspace[:3, 3],
        [0.0, 0.6, 0.0],
    )
    for name, p in EXP1_LEFT.items():
        np.testing.assert_allclose(cell.primary.keypoints[name], p)
    for name, p in EXP1_RIGHT.items():
        np.testing.assert_allclose(cell.followers[0].keypoints[name], p)


def test_model_has_the_contract_names(paper_model, cell):
    m = paper_model
    for arm in cell.arms:
        for j in UR_JOINTS:
            assert m.joint(f"{arm.name}/{j}").id >= 0
            assert m.actuator(f"{arm.name}/{j}").id >= 0
        assert m.site(f"{arm.name}/tcp").id >= 0
        assert m.actuator(f"{arm.name}/gripper").id >= 0
        assert m.camera(f"{arm.name}/overhead").id >= 0
        assert m.camera(f"{arm.name}/front").id >= 0
        for key in ("red", "blue", "green", "yellow"):
            assert m.geom(f"{arm.name}/{key}_block").id >= 0
    assert m.camera("cell/overview").id >= 0
    assert m.key("home").id >= 0
    # The 2F-85 URDF has 5 mimic joints per gripper: each one a joint equality.
    assert m.neq == 2 * 5
    assert all(m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT for i in range(m.neq))


def test_visual_meshes_are_kept(paper_model):
    m = paper_model
    visual = [
        i
        for i in range(m.ngeom)
        if m.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_contype[i] == 0
    ]
    # UR5e: 7 visual meshes, 2F-85: 9 per arm.
    assert len(visual) >= 2 * 14
    assert m.nmeshvert > 50_000


def test_blocks_sit_at_keypoints_in_world(paper_model, cell):
    d = mujoco.MjData(paper_model)
    mujoco.mj_forward(paper_model, d)
    for arm in cell.arms:
        for key, p_ws in arm.keypoints.items():
            p_world = arm.T_world_workspace[:3, :3] @ p_ws + arm.T_world_workspace[:3, 3]
            np.testing.assert_allclose(d.geom(f"{arm.name}/{key}_block").xpos, p_world, atol=1e-9)


def test_home_keyframe_points_the_gripper_down_at_the_keypoints(paper_model, cell):
    d = mujoco.MjData(paper_model)
    mujoco.mj_resetDataKeyframe(paper_model, d, paper_model.key("home").id)
    mujoco.mj_forward(paper_model, d)
    for arm in cell.arms:
        tcp = d.site(f"{arm.name}/tcp")
        p_ws = tcp.xpos - arm.T_world_workspace[:3, 3]
        np.testing.assert_allclose(p_ws, HOME_TCP_M, atol=2e-3)
        angle = quat_angle_wxyz(mat_to_wxyz(tcp.xmat.reshape(3, 3)), np.array(DOWN_WXYZ))
        assert angle < 1e-2


def test_one_second_of_physics_without_warnings(paper_model):
    d = mujoco.MjData(paper_model)
    mujoco.mj_resetDataKeyframe(paper_model, d, paper_model.key("home").id)
    d.ctrl[paper_model.actuator("left_arm/gripper").id] = 0.8
    d.ctrl[paper_model.actuator("right_arm/elbow_joint").id] = 0.3
    steps = round(1.0 / paper_model.opt.timestep)
    for _ in range(steps):
        mujoco.mj_step(paper_model, d)
    assert d.time == pytest.approx(1.0)
    assert all(d.warning[i].number == 0 for i in range(len(d.warning)))
    assert np.all(np.isfinite(d.qpos))
    # The mimic equalities hold: every finger joint follows finger_joint.
    lead = d.joint("left_arm/gripper/finger_joint").qpos[0]
    assert lead > 0.5
    assert abs(d.joint("left_arm/gripper/right_outer_knuckle_joint").qpos[0] - lead) < 0.02
    assert abs(d.joint("left_arm/gripper/left_inner_finger_joint").qpos[0] + lead) < 0.02


def test_spec_is_editable_before_compiling(cell):
    spec = build_spec(cell)
    spec.worldbody.add_geom(name="extra_marker", size=[0.01, 0, 0], pos=[0.5, 0.5, 1.5])
    m = build_model(cell, spec)
    assert m.geom("extra_marker").id >= 0
    assert m.key("home").id >= 0


def test_three_followers_compile():
    arms = (
        arm_at("a", "primary", (0.0, 0.0, 0.0), EXP1_LEFT),
        arm_at("b", "follower", (0.0, 0.6, 0.0), EXP1_RIGHT),
        arm_at("c", "follower", (0.0, 1.2, 0.0), EXP1_RIGHT),
        arm_at("d", "follower", (0.0, 1.8, 0.0), EXP1_RIGHT),
    )
    m = build_model(CellConfig(arms))
    assert m.nu == 4 * 7
    assert m.site("d/tcp").id >= 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"name": "bad/name"}, "arm name"),
        ({"role": "leader"}, "role"),
        ({"T_world_base": np.eye(3)}, "T_world_base"),
        ({"home_q": np.zeros(5)}, "home_q"),
        ({"keypoints": {"red": (0.0, float("nan"), 1.0)}}, "keypoint 'red'"),
    ],
)
def test_arm_config_rejects_bad_input(kwargs, message):
    base = dict(name="x", role="primary", T_world_base=np.eye(4), T_world_workspace=np.eye(4))
    with pytest.raises(SimError, match=message):
        ArmConfig(**{**base, **kwargs})


def test_cell_needs_exactly_one_primary():
    a = arm_at("a", "follower", (0, 0, 0))
    with pytest.raises(SimError, match="exactly one primary"):
        CellConfig((a,))
    with pytest.raises(SimError, match="unique"):
        CellConfig((arm_at("a", "primary", (0, 0, 0)), a))
    with pytest.raises(SimError, match="experiment"):
        paper_cell(3)
