"""End to end: capture both workspaces of the twin through REST from rendered images, fit
TA-DIFF, and drive the twin: the follower settles on its real block when the primary is at
its own."""

from __future__ import annotations

import ctypes.util
import os

# Before MuJoCo is imported (it reads MUJOCO_GL then): EGL, else OSMesa; never override.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "osmesa")

import cv2
import mujoco
import numpy as np
import pytest

from server.app import create_app
from server.settings import load_settings
from sim import ControlLoop, LoopConfig, MujocoBackend, build_model, build_spec, paper_cell
from sim.capture import TwinRenderer, add_tags, twin_camera
from sim.config import DOWN_WXYZ

TOKEN = "capture-e2e-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
W, H = 1280, 960
WORKSPACES = {"left_arm": "left", "right_arm": "right"}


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
        pngs = {}
        for c in cams:
            ok, buf = cv2.imencode(".png", cv2.cvtColor(r.render(data, c), cv2.COLOR_RGB2BGR))
            assert ok
            pngs[c] = buf.tobytes()
    return cell, tags, model, data, pngs


@pytest.fixture(scope="module")
def client(twin, tmp_path_factory):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from starlette.testclient import TestClient

    settings = load_settings(
        data_dir=tmp_path_factory.mktemp("e2e"),
        api_token=TOKEN,
        ui=False,
        loop=False,
        demo=False,
        max_body_bytes=64 << 20,
    )
    with TestClient(create_app(settings)) as c:
        yield c


def test_capture_fit_and_follow(twin, client):
    cell, tags, model, data, pngs = twin
    for arm in cell.arms:
        ws = WORKSPACES[arm.name]
        r = client.post("/api/v1/workspaces", json={"name": ws, "robot": arm.name}, headers=AUTH)
        assert r.status_code == 201, r.text
        tm = tags.tag_maps[arm.name]
        r = client.put(
            f"/api/v1/workspaces/{ws}/tags",
            headers=AUTH,
            json={
                "tags": {str(k): v for k, v in tm.keypoints.items()},
                "tag_size_m": tm.tag_size_m,
                "offset_m": tm.offset_m.tolist(),
            },
        )
        assert r.status_code == 200, r.text
        names = []
        for c in pngs:
            cam = twin_camera(model, data, c, W, H, arm.T_world_workspace)
            name = f"{ws}-{c.replace('/', '-')}"
            r = client.put(
                f"/api/v1/cameras/{name}",
                headers=AUTH,
                json={
                    "workspace": ws,
                    "width": W,
                    "height": H,
                    "K": cam.K.tolist(),
                    "dist": [],
                    "T_workspace_camera": cam.T_workspace_camera.tolist(),
                },
            )
            assert r.status_code == 201, r.text
            names.append(name)
        files = [("image", (f"{c}.png", png, "image/png")) for c, png in pngs.items()]
        r = client.post(
            f"/api/v1/workspaces/{ws}/capture", headers=AUTH, files=files, data={"camera": names}
        )
        assert r.status_code == 200, r.text
        assert r.json()["missing"] == []
        stored = client.get(f"/api/v1/workspaces/{ws}", headers=AUTH).json()["keypoints"]
        assert {k["name"] for k in stored} == set(arm.keypoints)
        for k in stored:
            assert k["source"] == "apriltag"
            assert np.linalg.norm(np.subtract(k["position"], arm.keypoints[k["name"]])) < 0.005

    r = client.post(
        "/api/v1/maps",
        headers=AUTH,
        # TA-DIFF's default tolerance is on the mean error: with it the fit leaves ~13 mm
        # at `green` even from exact keypoints.
        json={
            "primary": "left",
            "follower": "right",
            "method": "tadiff",
            "options": {"tol_m": 0.001},
        },
    )
    assert r.status_code == 201, r.text
    fitted = client.app.state.services.maps.get_map(r.json()["id"])

    primary, follower = cell.primary, cell.followers[0]
    backend = MujocoBackend(cell, build_model(cell))
    loop = ControlLoop(cell, backend, LoopConfig())
    down = np.array(DOWN_WXYZ)
    try:
        p0 = np.mean(primary.keypoint_array(), axis=0)
        loop.set_primary_target(p0, down)
        loop.engage()
        loop.set_follower_map(follower.name, fitted, map_id="captured")
        errors: dict[str, float] = {}
        for name in primary.keypoints:
            goal = np.array(primary.keypoints[name])  # the real block, not the captured one
            settled = 0
            for _ in range(4000):  # at most 8 s at 500 Hz; settled = 0.5 s within 1 mm
                loop.set_primary_target(goal, down)
                snap = loop.run_ticks(1)
                near = np.linalg.norm(snap.robots[primary.name].actual_position - goal) < 1e-3
                settled = settled + 1 if near else 0
                if settled >= 250:
                    break
            assert snap.fault is None, snap.fault
            assert settled >= 250, f"primary did not settle on {name}"
            got = snap.robots[follower.name].actual_position
            errors[name] = float(np.linalg.norm(got - follower.keypoints[name]))
        print("follower error at each real block [m]:", errors)  # shown with pytest -s
        assert max(errors.values()) < 0.010, errors
    finally:
        loop.stop()
        backend.close()


def test_capture_from_the_twin_cameras(twin, client):
    cell = twin[0]
    arm = cell.arms[1]
    r = client.post(
        "/api/v1/workspaces", json={"name": "twin-right", "robot": arm.name}, headers=AUTH
    )
    assert r.status_code == 201, r.text
    cams = [f"{arm.name}/overhead", f"{arm.name}/front", "left_arm/overhead"]
    r = client.post(
        "/api/v1/workspaces/twin-right/capture?dry_run=true",
        headers=AUTH,
        data={"twin_camera": cams},
    )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["dry_run"] and out["missing"] == []
    for c in out["changes"]:
        assert np.linalg.norm(np.subtract(c["position"], arm.keypoints[c["name"]])) < 0.005
    assert client.get("/api/v1/workspaces/twin-right", headers=AUTH).json()["keypoints"] == []
    r = client.post(
        "/api/v1/workspaces/twin-right/capture",
        headers=AUTH,
        data={"twin_camera": ["no/such_camera"]},
    )
    assert r.status_code == 422 and r.json()["error"]["field"] == "twin_camera"
    r = client.post(
        "/api/v1/workspaces/twin-right/capture",
        headers=AUTH,
        data={"twin_camera": cams, "camera": "x"},
    )
    assert r.status_code == 422 and r.json()["error"]["field"] == "twin_camera"


def test_a_twin_capture_for_a_robot_the_twin_lacks_is_a_conflict(twin, client):
    r = client.post("/api/v1/workspaces", json={"name": "elsewhere", "robot": "ur10"}, headers=AUTH)
    assert r.status_code == 201, r.text
    r = client.post(
        "/api/v1/workspaces/elsewhere/capture",
        headers=AUTH,
        data={"twin_camera": ["left_arm/overhead"]},
    )
    err = r.json()["error"]
    assert r.status_code == 409 and err["code"] == "not_a_twin_arm", r.text
    assert err["field"] == "robot" and "ur10" in err["message"]
