"""AprilTag capture on synthetic images: tags warped into images at known poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim.capture as cap
from sim.capture import (
    CameraModel,
    CaptureConfig,
    CaptureError,
    Frame,
    PlacedTag,
    TagMap,
    capture_keypoints,
    decode_image,
    detect_tags,
    draw_tags,
    estimate_tag_pose,
    fuse_observations,
    look_at,
    observation,
    pinhole,
    read_frames,
    tag_image,
    tag_object_points,
)


def test_every_exported_name_imports():
    for name in cap.__all__:
        assert getattr(cap, name) is not None, name


def _pose(xyz, yaw=0.0, tilt=0.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zx", [yaw, tilt]).as_matrix()
    T[:3, 3] = xyz
    return T


def _scene(rng, n=4, size=0.04):
    tags = [
        PlacedTag(
            i, _pose([0.45 + 0.1 * i, 0.25 + 0.1 * rng.random(), 0.05], rng.uniform(-3, 3)), size
        )
        for i in range(n)
    ]
    return tags, TagMap.create({i: f"k{i}" for i in range(n)}, size)


def _cam(w=1280, h=960, eye=(0.6, -0.4, 0.9)):
    return pinhole("cam", w, h, 45.0, look_at(eye, [0.6, 0.3, 0.0]))


def test_tag_image_decodes_to_its_own_id():
    img = tag_image(42, cell_px=10, margin_cells=1)
    assert img.shape == (100, 100) and img.dtype == np.uint8
    canvas = np.full((200, 200), 255, np.uint8)
    canvas[50:150, 50:150] = img
    assert [d.tag_id for d in detect_tags(canvas)] == [42]
    with pytest.raises(CaptureError, match="tag_id"):
        tag_image(587)


def test_mirrored_tag_is_not_detected():
    canvas = np.full((200, 200), 255, np.uint8)
    canvas[50:150, 50:150] = tag_image(7, cell_px=10)
    assert detect_tags(cv2.flip(canvas, 1)) == ()


def test_corners_are_subpixel_accurate():
    rng = np.random.default_rng(1)
    errs = []
    for trial in range(15):
        cam = _cam(eye=(0.6 + rng.normal() * 0.2, -0.5, 1.0))
        T = _pose([0.6 + rng.normal() * 0.1, 0.25, 0.05], rng.uniform(-3, 3))
        img = draw_tags(cam, [PlacedTag(0, T, 0.04)], noise_std=2, blur_px=0.7, seed=trial)
        truth = cam.project(tag_object_points(0.04) @ T[:3, :3].T + T[:3, 3])
        (det,) = detect_tags(img)
        errs.append(det.corners_px - truth)
    rms = float(np.sqrt((np.array(errs) ** 2).sum(-1).mean()))
    # Raw cv2.aruco corners are off by ~0.5-0.75 px here; the edge fit gets ~0.25.
    assert rms < 0.35


def test_single_view_pose_and_view_angle():
    cam = _cam()
    T = _pose([0.6, 0.3, 0.05], 0.3)
    img = draw_tags(cam, [PlacedTag(3, T, 0.06)])
    (det,) = detect_tags(img)
    pose = estimate_tag_pose(det, cam, 0.06)
    assert np.linalg.norm(pose.T_workspace_tag[:3, 3] - T[:3, 3]) < 0.004
    assert pose.T_workspace_tag[:3, 2] @ T[:3, 2] > np.cos(np.radians(3))
    ray = T[:3, 3] - cam.T_workspace_camera[:3, 3]
    expected = np.arccos(-ray @ T[:3, 2] / np.linalg.norm(ray))
    assert abs(pose.view_angle_rad - expected) < np.radians(3)
    assert pose.reprojection_error_px < 0.5
    assert pose.side_px > 30


def test_capture_fuses_frames_and_cameras():
    rng = np.random.default_rng(2)
    tags, tm = _scene(rng)
    cams = [_cam(eye=e) for e in ((0.6, -0.4, 0.9), (1.4, 0.3, 0.9), (0.2, 0.9, 1.0))]
    frames = [
        Frame(draw_tags(c, tags, noise_std=2, blur_px=0.7, seed=s), c)
        for s, c in enumerate(cams * 2)
    ]
    single = capture_keypoints(frames[:1], tm)
    fused = capture_keypoints(frames, tm)
    truth = {f"k{t.tag_id}": t.T_workspace_tag[:3, 3] for t in tags}

    def errors(res):
        return np.array([np.linalg.norm(res.keypoints[k] - truth[k]) for k in truth])

    assert set(fused.keypoints) == set(truth) and fused.missing == ()
    assert np.median(errors(fused)) < 0.002
    assert np.median(errors(fused)) < np.median(errors(single))
    for rep in fused.reports:
        assert rep.detections == 6 and rep.used >= 5
        assert rep.spread_m < 0.02
    for t in fused.tags:
        assert t.reprojection_error_px < 1.0 and t.wxyz is not None


def test_offset_moves_keypoint_along_tag_axes():
    cam = _cam()
    T = _pose([0.6, 0.3, 0.05], 0.0, 0.4)
    img = draw_tags(cam, [PlacedTag(0, T, 0.06)])
    res = capture_keypoints([Frame(img, cam)], TagMap.create({0: "k"}, 0.06, (0, 0, -0.02)))
    expected = T[:3, 3] + T[:3, :3] @ np.array([0, 0, -0.02])
    assert np.linalg.norm(res.keypoints["k"] - expected) < 0.005


def test_missing_and_unknown_tags_are_listed():
    rng = np.random.default_rng(3)
    tags, _ = _scene(rng, n=3)
    cam = _cam()
    img = draw_tags(cam, tags)
    tm = TagMap.create({0: "a", 1: "b", 9: "never_seen"}, 0.04)
    res = capture_keypoints([Frame(img, cam)], tm)
    assert res.missing == ("never_seen",)
    assert res.unknown_ids == (2,)
    (unseen,) = [r for r in res.reports if r.keypoint == "never_seen"]
    assert unseen.detections == 0 and unseen.position_m is None


def test_small_and_oblique_tags_are_rejected_with_reasons():
    cam = _cam()
    small = PlacedTag(0, _pose([0.5, 0.3, 0.05]), 0.02)
    oblique = PlacedTag(1, _pose([0.75, 0.3, 0.05], 0.0, np.radians(-30)), 0.06)
    good = PlacedTag(2, _pose([0.62, 0.3, 0.05]), 0.06)
    img = draw_tags(cam, [small, oblique, good])
    tm = TagMap.create({0: "small", 1: "oblique", 2: "good"}, 0.06)
    # Tag 0 is ~16 px wide, tag 1 is seen ~70 deg off its normal.
    cfg = CaptureConfig(min_side_px=20, max_view_angle_deg=60)
    res = capture_keypoints([Frame(img, cam)], tm, cfg)
    reasons = {r.keypoint: r.rejections for r in res.reports}
    assert reasons["good"] == {}
    assert reasons["small"] == {cap.TOO_SMALL: 1}
    assert reasons["oblique"] == {cap.TOO_OBLIQUE: 1}
    assert set(res.missing) == {"small", "oblique"}


def test_fusion_rejects_a_gross_outlier_and_triangulates():
    rng = np.random.default_rng(4)
    truth = np.array([0.5, 0.3, 0.1])
    cams = [np.array([0.5, -0.7, 0.1]), np.array([1.5, 0.3, 0.1])]
    obs = []
    for c in cams:
        ray = (truth - c) / np.linalg.norm(truth - c)
        for _ in range(3):
            # Depth error along the ray (the weak direction of a single view).
            p = truth + ray * rng.normal(0, 0.01) + rng.normal(0, 0.0002, 3)
            obs.append(observation(p, c, 800.0, 25.0, 0.3))
    obs.append(observation(truth + np.array([0.05, 0.0, 0.0]), cams[0], 800.0, 25.0, 0.3))
    fused = fuse_observations(obs)
    assert not fused.inliers[-1] and fused.inliers[:-1].all()
    assert np.linalg.norm(fused.position - truth) < 0.0015
    assert fused.sigma_m < 0.005


def test_bad_inputs_raise_capture_errors():
    cam = _cam()
    tm = TagMap.create({0: "a"}, 0.04)
    with pytest.raises(CaptureError, match="frames"):
        capture_keypoints([], tm)
    with pytest.raises(CaptureError, match="uint8"):
        capture_keypoints([Frame(np.zeros((960, 1280), np.float32), cam)], tm)
    with pytest.raises(CaptureError, match="no AprilTag"):
        capture_keypoints([Frame(np.full((960, 1280), 128, np.uint8), cam)], tm)
    with pytest.raises(CaptureError, match="aspect"):
        capture_keypoints([Frame(np.full((960, 960), 128, np.uint8), cam)], tm)
    img = draw_tags(cam, [PlacedTag(5, _pose([0.6, 0.3, 0.05]), 0.04)])
    with pytest.raises(CaptureError, match=r"ids \[5\] are not in the tag map") as exc:
        capture_keypoints([Frame(img, cam)], tm)
    assert exc.value.field == "image"


def test_half_resolution_image_uses_scaled_intrinsics():
    cam = _cam()
    T = _pose([0.6, 0.3, 0.05])
    img = draw_tags(cam.scaled_to(640, 480), [PlacedTag(0, T, 0.06)])
    res = capture_keypoints([Frame(img, cam)], TagMap.create({0: "a"}, 0.06))
    assert np.linalg.norm(res.keypoints["a"] - T[:3, 3]) < 0.01


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"K": np.eye(2)}, "camera.K"),
        ({"K": np.zeros((3, 4))}, "camera.K"),
        ({"K": [[-5, 0, 10], [0, 5, 10], [0, 0, 1]]}, "camera.K"),
        ({"K": [[5, 0, 10], [0, 5, 10], [0, 0, 2]]}, "camera.K"),
        ({"K": [[5, 0, 100], [0, 5, 10], [0, 0, 1]]}, "camera.K"),
        ({"dist": [0.1, 0.2, 0.3]}, "camera.dist"),
        ({"dist": [float("nan")] * 5}, "camera.dist"),
        ({"width": 0}, "camera.width"),
        ({"height": 2.5}, "camera.height"),
        ({"T_workspace_camera": np.eye(3)}, "camera.T_workspace_camera"),
        ({"T_workspace_camera": np.diag([1, 1, -1, 1])}, "camera.T_workspace_camera"),
        ({"T_workspace_camera": 2 * np.eye(4)}, "camera.T_workspace_camera"),
        ({"name": ""}, "camera.name"),
    ],
)
def test_camera_validation_names_the_field(kwargs, field):
    args = {
        "name": "c",
        "K": [[5, 0, 10], [0, 5, 10], [0, 0, 1]],
        "dist": (),
        "width": 20,
        "height": 20,
        "T_workspace_camera": np.eye(4),
    }
    args.update(kwargs)
    with pytest.raises(CaptureError) as exc:
        CameraModel.create(**args)
    assert exc.value.field == field
    assert field in str(exc.value)


def test_camera_round_trip_and_flat_intrinsics():
    cam = CameraModel.create(
        "c",
        [5, 0, 10, 0, 5, 10, 0, 0, 1],
        [0.1, 0, 0, 0, 0],
        20,
        20,
        look_at([0, 0, 1], [0.1, 0, 0]),
    )
    again = CameraModel.from_dict(cam.to_dict())
    assert again.K.shape == (3, 3)
    np.testing.assert_allclose(again.T_workspace_camera, cam.T_workspace_camera)
    with pytest.raises(CaptureError, match=r"camera\.K"):
        CameraModel.from_dict({"name": "c", "width": 1, "height": 1})


def test_tag_map_validation():
    tm = TagMap.create({"3": "red", 4: "red", 5: "blue"}, 0.03, (0, 0, -0.02))
    assert tm.tags_of("red") == (3, 4) and tm.keypoint_names == ("red", "blue")
    assert TagMap.from_dict(tm.to_dict()).to_dict() == tm.to_dict()
    for bad, field in [
        ({}, "tag_map.keypoints"),
        ({"x": "red"}, "tag_map.keypoints"),
        ({-1: "red"}, "tag_map.keypoints"),
        ({600: "red"}, "tag_map.keypoints"),
        ({1: ""}, "tag_map.keypoints"),
    ]:
        with pytest.raises(CaptureError) as exc:
            TagMap.create(bad, 0.03)
        assert exc.value.field == field
    with pytest.raises(CaptureError, match="tag_size_m"):
        TagMap.create({1: "a"}, 0)
    with pytest.raises(CaptureError, match="offset_m"):
        TagMap.create({1: "a"}, 0.03, (0, 0))


def test_capture_config_validation():
    with pytest.raises(CaptureError, match="min_side_px"):
        CaptureConfig(min_side_px=-1)
    with pytest.raises(CaptureError, match="max_view_angle_deg"):
        CaptureConfig(max_view_angle_deg=95)


def test_decode_image_accepts_images_and_refuses_the_rest():
    img = draw_tags(_cam(640, 480), [PlacedTag(1, _pose([0.6, 0.3, 0.05]), 0.06)])
    ok, png = cv2.imencode(".png", img)
    assert ok
    decoded = decode_image(png.tobytes())
    np.testing.assert_array_equal(decoded, img)
    with pytest.raises(CaptureError, match="not a decodable image"):
        decode_image(b"this is not an image at all")
    with pytest.raises(CaptureError, match="empty"):
        decode_image(b"")


def test_read_frames_from_a_video_file(tmp_path):
    cam = _cam(640, 480)
    img = draw_tags(cam, [PlacedTag(1, _pose([0.6, 0.3, 0.05]), 0.06)])
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    assert writer.isOpened()
    for _ in range(4):
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    frames = read_frames(str(path), n_frames=3, timeout_s=5.0)
    assert len(frames) == 3 and frames[0].shape[:2] == (480, 640)
    res = capture_keypoints([Frame(f, cam) for f in frames], TagMap.create({1: "a"}, 0.06))
    assert "a" in res.keypoints
    with pytest.raises(CaptureError, match="cannot open"):
        read_frames(str(tmp_path / "missing.avi"), n_frames=1, timeout_s=1.0)
