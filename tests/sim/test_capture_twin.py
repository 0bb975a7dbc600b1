"""Capture on the MuJoCo twin: tags on the target blocks, rendered from the scene cameras."""

from __future__ import annotations

import ctypes.util
import os

# Before MuJoCo is imported (it reads MUJOCO_GL then): EGL, else OSMesa; never override.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "osmesa")

import mujoco
import numpy as np
import pytest

from sim.capture import (
    Frame,
    TwinRenderer,
    add_tags,
    capture_keypoints,
    detect_tags,
    twin_camera,
)
from sim.config import paper_cell
from sim.scene import build_model, build_spec

W, H = 1280, 960


@pytest.fixture(scope="module")
def twin():
    cell = paper_cell(1)
    spec = build_spec(cell)
    tags = add_tags(spec, cell)
    model = build_model(cell, spec)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    cams = [model.camera(i).name for i in range(model.ncam)]
    with TwinRenderer(model, W, H) as r:
        images = {c: r.render(data, c) for c in cams}
    return cell, tags, model, data, images


def _frames(twin, arm):
    _, _, model, data, images = twin
    return [
        Frame(img, twin_camera(model, data, c, W, H, arm.T_world_workspace))
        for c, img in images.items()
    ]


def test_every_block_face_has_a_tag_with_a_consistent_map(twin):
    cell, tags, model, _, _ = twin
    assert set(tags.tag_maps) == {"left_arm", "right_arm"}
    all_ids = [i for tm in tags.tag_maps.values() for i in tm.keypoints]
    assert len(all_ids) == len(set(all_ids)) == 2 * 4 * 5
    for arm in cell.arms:
        tm = tags.tag_maps[arm.name]
        assert set(tm.keypoint_names) == set(arm.keypoints)
        block = model.geom(f"{arm.name}/red_block")
        np.testing.assert_allclose(tm.offset_m, [0, 0, -block.size[0]])
        assert 0.8 * 2 * block.size[0] < tm.tag_size_m < 2 * block.size[0]


def test_captured_keypoints_match_the_blocks(twin):
    cell, tags, _, _, _ = twin
    errors = []
    for arm in cell.arms:
        res = capture_keypoints(_frames(twin, arm), tags.tag_maps[arm.name])
        assert res.missing == (), (arm.name, [r.to_dict() for r in res.reports])
        # The other arm's tags are in view too: unknown to this workspace's map.
        assert res.unknown_ids
        for name, p in res.keypoints.items():
            errors.append(np.linalg.norm(p - arm.keypoints[name]))
    errors = np.array(errors)
    assert np.median(errors) <= 0.005  # the target
    assert errors.max() <= 0.01


def test_tag_orientation_matches_the_rendered_geom(twin):
    cell, tags, model, data, _ = twin
    arm = cell.arms[0]
    res = capture_keypoints(_frames(twin, arm), tags.tag_maps[arm.name])
    R_ws_world = arm.T_world_workspace[:3, :3].T
    checked = 0
    for t in res.tags:
        if t.wxyz is None:
            continue
        R_true = R_ws_world @ data.geom_xmat[model.geom(tags.geoms[t.tag_id]).id].reshape(3, 3)
        q_true = np.zeros(4)
        mujoco.mju_mat2Quat(q_true, R_true.reshape(9))
        assert abs(float(q_true @ t.wxyz)) > np.cos(np.radians(3) / 2), t.tag_id
        checked += 1
    assert checked >= 8


def test_single_overhead_frame_is_within_a_few_millimetres(twin):
    cell, tags, _, _, _ = twin
    arm = cell.arms[1]
    frames = [f for f in _frames(twin, arm) if f.camera.name == f"{arm.name}/overhead"]
    res = capture_keypoints(frames, tags.tag_maps[arm.name])
    errs = [np.linalg.norm(p - arm.keypoints[k]) for k, p in res.keypoints.items()]
    assert len(errs) >= 3 and np.median(errs) < 0.006


def test_twin_camera_projects_blocks_onto_their_detected_tags(twin):
    cell, tags, model, data, images = twin
    arm = cell.arms[0]
    cam = twin_camera(model, data, f"{arm.name}/overhead", W, H, arm.T_world_workspace)
    dets = {d.tag_id: d for d in detect_tags(images[cam.name])}
    top_ids = [
        i
        for i, n in tags.tag_maps[arm.name].keypoints.items()
        if tags.geoms[i].endswith(f"_tag{i}") and (i - min(tags.geoms)) % 5 == 0
    ]
    seen = [i for i in top_ids if i in dets]
    assert seen
    for i in seen:
        centre_world = data.geom_xpos[model.geom(tags.geoms[i]).id]
        centre_ws = np.linalg.inv(arm.T_world_workspace) @ np.append(centre_world, 1)
        uv = cam.project(centre_ws[:3])[0]
        assert np.linalg.norm(uv - dets[i].corners_px.mean(0)) < 1.0
