"""`POST /api/v1/workspaces/{name}/capture` and tag maps, on synthetic tag images."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from server.app import create_app
from server.settings import load_settings
from sim.capture import PlacedTag, draw_tags, look_at, pinhole

TOKEN = "capture-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
W, H = 1280, 960
TRUTH = {
    "red": (0.45, 0.20, 0.05),
    "blue": (0.70, 0.22, 0.05),
    "green": (0.72, 0.45, 0.05),
    "yellow": (0.47, 0.43, 0.08),
}
TAGS = {"0": "red", "1": "blue", "2": "green", "3": "yellow"}
SIZE = 0.05


def _camera(eye=(0.6, -0.3, 0.9)):
    return pinhole("top", W, H, 45.0, look_at(eye, [0.6, 0.32, 0.0]))


def _png(img):
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _image(ids=(0, 1, 2, 3), cam=None, seed=0):
    cam = cam or _camera()
    tags = []
    for i in ids:
        T = np.eye(4)
        T[:3, 3] = TRUTH[TAGS[str(i)]] if str(i) in TAGS else (0.5 + 0.08 * (i % 4), 0.32, 0.05)
        tags.append(PlacedTag(i, T, SIZE))
    return _png(draw_tags(cam, tags, noise_std=1.5, blur_px=0.6, seed=seed))


@pytest.fixture()
def client(tmp_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from starlette.testclient import TestClient

    settings = load_settings(
        data_dir=tmp_path,
        api_token=TOKEN,
        ui=False,
        loop=False,
        demo=False,
        max_body_bytes=16 << 20,
    )
    with TestClient(create_app(settings)) as c:
        for name, robot, shift in (("left", "left_arm", 0.0), ("right", "right_arm", 0.05)):
            kps = [
                {"name": k, "position": [p[0] + shift, p[1] - 0.03, p[2] + 0.9]}
                for k, p in TRUTH.items()
            ]
            r = c.post(
                "/api/v1/workspaces",
                json={"name": name, "robot": robot, "keypoints": kps},
                headers=AUTH,
            )
            assert r.status_code == 201, r.text
        r = c.put(
            "/api/v1/workspaces/left/tags",
            json={"tags": TAGS, "tag_size_m": SIZE, "offset_m": [0, 0, 0]},
            headers=AUTH,
        )
        assert r.status_code == 200, r.text
        cam = _camera()
        r = c.put(
            "/api/v1/cameras/top",
            headers=AUTH,
            json={
                "workspace": "left",
                "width": W,
                "height": H,
                "K": cam.K.tolist(),
                "dist": [],
                "T_workspace_camera": cam.T_workspace_camera.tolist(),
            },
        )
        assert r.status_code == 201, r.text
        yield c


def _capture(client, files, data, dry_run=False, ws="left"):
    return client.post(
        f"/api/v1/workspaces/{ws}/capture" + ("?dry_run=true" if dry_run else ""),
        files=files,
        data=data,
        headers=AUTH,
    )


def _keypoints(client, ws="left"):
    ws_ = client.get(f"/api/v1/workspaces/{ws}", headers=AUTH).json()
    return {k["name"]: (k["position"], k["source"]) for k in ws_["keypoints"]}, ws_["revision"]


def test_tag_map_round_trip_and_validation(client):
    r = client.get("/api/v1/workspaces/left/tags", headers=AUTH)
    assert r.status_code == 200 and r.json()["tags"] == TAGS and r.json()["tag_size_m"] == SIZE
    assert client.get("/api/v1/workspaces/right/tags", headers=AUTH).status_code == 404
    for body, field in [
        ({"tags": {"x": "red"}, "tag_size_m": 0.05}, "tags"),
        ({"tags": {"1000": "red"}, "tag_size_m": 0.05}, "tags"),
        ({"tags": {}, "tag_size_m": 0.05}, "tags"),
        ({"tags": {"1": "red"}, "tag_size_m": 0}, "tag_size_m"),
        ({"tags": {"1": "red"}, "tag_size_m": 0.05, "offset_m": [0, 0]}, "offset_m"),
        ({"tags": {"1": "bad name!"}, "tag_size_m": 0.05}, "tags.1"),
    ]:
        r = client.put("/api/v1/workspaces/left/tags", json=body, headers=AUTH)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["error"]["field"] == field, r.json()
    assert client.get("/api/v1/workspaces/left/tags", headers=AUTH).json()["tags"] == TAGS
    r = client.put(
        "/api/v1/workspaces/nowhere/tags", json={"tags": TAGS, "tag_size_m": 0.05}, headers=AUTH
    )
    assert r.status_code == 404


def test_capture_updates_keypoints_and_marks_maps_stale(client):
    r = client.post(
        "/api/v1/maps",
        json={"primary": "left", "follower": "right", "method": "tadiff"},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    map_id = r.json()["id"]
    _, rev0 = _keypoints(client)
    files = [
        ("image", ("a.png", _image(seed=1), "image/png")),
        ("image", ("b.png", _image(seed=2), "image/png")),
    ]
    r = _capture(client, files, {"camera": "top"})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["applied"] and not out["dry_run"] and out["n_frames"] == 2
    assert out["missing"] == [] and out["unknown_ids"] == []
    assert out["stale_maps"] == [map_id] and out["revision"] == rev0 + 1
    assert {c["name"] for c in out["changes"]} == set(TRUTH)
    assert all(c["previous_source"] == "manual" and c["change_m"] > 0.5 for c in out["changes"])
    for rep in out["keypoints"]:
        assert rep["detections"] == 2 and rep["used"] == 2
    kps, rev = _keypoints(client)
    assert rev == rev0 + 1
    for name, (pos, source) in kps.items():
        assert source == "apriltag"
        assert np.linalg.norm(np.subtract(pos, TRUTH[name])) < 0.005
    assert client.get(f"/api/v1/maps/{map_id}", headers=AUTH).json()["stale"] is True


def test_dry_run_reports_but_stores_nothing(client):
    before = _keypoints(client)
    files = [("image", ("a.png", _image(), "image/png"))]
    r = _capture(client, files, {"camera": "top"}, dry_run=True)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["dry_run"] and not out["applied"]
    assert out["revision"] == before[1] + 1  # what it would be
    assert len(out["changes"]) == 4
    assert _keypoints(client) == before


def test_inline_camera_params_and_partial_view(client):
    cam = _camera()
    params = {"K": cam.K.tolist(), "T_workspace_camera": cam.T_workspace_camera.tolist()}
    files = [("image", ("a.png", _image(ids=(0, 1, 7)), "image/png"))]
    r = _capture(client, files, {"camera_params": json.dumps(params)})
    assert r.status_code == 200, r.text
    out = r.json()
    assert sorted(out["missing"]) == ["green", "yellow"] and out["unknown_ids"] == [7]
    kps, _ = _keypoints(client)
    assert kps["red"][1] == "apriltag" and kps["green"][1] == "manual"


def test_one_off_tag_map_in_the_request(client):
    files = [("image", ("a.png", _image(ids=(0,)), "image/png"))]
    tag_map = {"tags": {"0": "marker"}, "tag_size_m": SIZE}
    r = _capture(client, files, {"camera": "top", "tag_map": json.dumps(tag_map)})
    assert r.status_code == 200, r.text
    kps, _ = _keypoints(client)
    assert kps["marker"][1] == "apriltag"
    assert np.linalg.norm(np.subtract(kps["marker"][0], TRUTH["red"])) < 0.005


def _bad_cases():
    cam = _camera()
    good_params = {"K": cam.K.tolist(), "T_workspace_camera": cam.T_workspace_camera.tolist()}
    blank = _png(np.full((H, W), 200, np.uint8))
    return [
        (
            "not an image",
            [("image", ("a.png", b"GIF89a-not-really", "image/png"))],
            {"camera": "top"},
            "image",
            "not a decodable image",
        ),
        (
            "empty file",
            [("image", ("a.png", b"", "image/png"))],
            {"camera": "top"},
            "image",
            "empty",
        ),
        (
            "intrinsics shape",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera_params": json.dumps({**good_params, "K": [[1, 0], [0, 1]]})},
            "camera_params.K",
            "3x3",
        ),
        (
            "extrinsics shape",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera_params": json.dumps({**good_params, "T_workspace_camera": [[1, 0, 0]]})},
            "camera_params.T_workspace_camera",
            "4x4",
        ),
        (
            "bad json",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera_params": "{K: nope"},
            "camera_params",
            "JSON",
        ),
        (
            "no tag",
            [("image", ("a.png", blank, "image/png"))],
            {"camera": "top"},
            "image",
            "no AprilTag",
        ),
        (
            "unknown ids",
            [("image", ("a.png", _image(ids=(9, 10)), "image/png"))],
            {"camera": "top"},
            "image",
            "[9, 10] are not in the tag map",
        ),
        ("no camera", [("image", ("a.png", _image(), "image/png"))], {}, "camera", "exactly one"),
        (
            "two cameras",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera": "top", "camera_params": json.dumps(good_params)},
            "camera",
            "exactly one",
        ),
        ("no image", None, {"camera": "top"}, "image", "required"),
        # An empty part is no "left out": the form parser would read it so.
        (
            "empty stream",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera": "top", "stream": ""},
            "stream",
            "empty part",
        ),
        (
            "unknown part",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera": "top", "detector": "fast"},
            "detector",
            "unknown part",
        ),
        (
            "empty camera_params",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera": "top", "camera_params": ""},
            "camera_params",
            "empty part",
        ),
        (
            "bad stream",
            None,
            {"camera": "top", "stream": "/nonexistent/video.avi"},
            "stream",
            "neither a device index",
        ),
        (
            "bad device",
            None,
            {"camera": "top", "stream": "9"},
            "stream",
            "cannot open",
        ),
        (
            "aspect",
            [("image", ("a.png", _png(np.full((500, 500), 200, np.uint8)), "image/png"))],
            {"camera": "top"},
            "image",
            "aspect",
        ),
        (
            "bad tag map",
            [("image", ("a.png", _image(), "image/png"))],
            {"camera": "top", "tag_map": json.dumps({"tags": {"0": "red"}})},
            "tag_map.tag_size_m",
            "required",
        ),
    ]


@pytest.mark.parametrize("case", _bad_cases(), ids=lambda c: c[0])
def test_bad_input_is_422_and_keypoints_are_untouched(client, case):
    _, files, data, field, words = case
    before = _keypoints(client)
    r = _capture(client, files, data)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field, err
    assert words in err["message"], err
    assert _keypoints(client) == before


def test_other_workspace_camera_unknown_camera_and_missing_tag_map(client):
    files = [("image", ("a.png", _image(), "image/png"))]
    # What the stored state lacks is a conflict (409), not a malformed form.
    r = _capture(client, files, {"camera": "top"}, ws="right")
    assert r.status_code == 409 and r.json()["error"]["field"] == "tag_map", r.text
    assert r.json()["error"]["code"] == "no_tag_map"
    client.put(
        "/api/v1/workspaces/right/tags", json={"tags": TAGS, "tag_size_m": SIZE}, headers=AUTH
    )
    r = _capture(client, files, {"camera": "top"}, ws="right")
    err = r.json()["error"]
    assert r.status_code == 409 and err["code"] == "other_workspace", r.text
    assert err["field"] == "camera" and "registered for workspace 'left'" in err["message"]
    r = _capture(client, files, {"camera": "nope"})
    assert r.status_code == 404 and r.json()["error"]["field"] == "camera"
    r = _capture(client, files, {"camera": "top"}, ws="nowhere")
    assert r.status_code == 404
    r = client.post("/api/v1/workspaces/left/capture", files=files, data={"camera": "top"})
    assert r.status_code == 401


def test_all_sightings_rejected_is_422_with_reasons(client):
    from scipy.spatial.transform import Rotation

    # A tag tilted away from the camera: seen ~81 deg off its normal (limit 75).
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", np.radians(-45)).as_matrix()
    T[:3, 3] = (0.6, 0.32, 0.05)
    img = _png(draw_tags(_camera(), [PlacedTag(0, T, 0.08)]))
    tag_map = {"tags": {"0": "red"}, "tag_size_m": 0.08}
    before = _keypoints(client)
    r = _capture(
        client,
        [("image", ("a.png", img, "image/png"))],
        {"camera": "top", "tag_map": json.dumps(tag_map)},
    )
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == "image"
    assert "no usable tag (red: too_oblique x1)" in err["message"]
    assert _keypoints(client) == before


def test_stream_source_and_camera_count(client, tmp_path):
    frame = cv2.imdecode(np.frombuffer(_image(), np.uint8), cv2.IMREAD_COLOR)
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    assert writer.isOpened()
    for _ in range(3):
        writer.write(frame)
    writer.release()
    r = _capture(client, None, {"camera": "top", "stream": str(path), "n_frames": "2"})
    assert r.status_code == 200, r.text
    assert r.json()["n_frames"] == 2 and r.json()["missing"] == []
    files = [("image", ("a.png", _image(), "image/png"))] * 3
    r = _capture(client, files, {"camera": ["top", "top"]})
    assert r.status_code == 422 and "2 cameras for 3 images" in r.json()["error"]["message"]
