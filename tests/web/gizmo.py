"""Drive the transform gizmo with the mouse, as an operator does.

The browser reports its camera to the server (viser's `client.camera`, OpenCV convention:
+z forward, +y down); projecting the gizmo's arrow through it gives the pixels to drag.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

GIZMO_SCALE = 0.25  # web.ui adds the gizmo at this scale
GRAB_AT = 0.75  # along an arrow, as a fraction of the scale (the arrow's shaft)


def project(camera: Any, p_world: np.ndarray) -> tuple[float, float]:
    """Point (3,) in the world -> (u, v) in [0, 1] across the rendered image (viser renders
    at a reduced pixel ratio when frames are slow: image pixels are not CSS pixels)."""
    R_world_cam = Rotation.from_quat(np.asarray(camera.wxyz), scalar_first=True).as_matrix()
    p_cam = R_world_cam.T @ (np.asarray(p_world, dtype=float) - np.asarray(camera.position))
    if p_cam[2] <= 0:
        raise AssertionError(f"point {p_world} is behind the camera")
    f = camera.image_height / 2.0 / np.tan(camera.fov / 2.0)
    return (
        0.5 + f * p_cam[0] / p_cam[2] / camera.image_width,
        0.5 + f * p_cam[1] / p_cam[2] / camera.image_height,
    )


def settled_camera(client: Any, timeout_s: float = 10.0) -> Any:
    """The tab's camera once it stopped moving (a drag that missed the gizmo orbits the view,
    with inertia, and the browser reports the camera a little later)."""
    deadline = time.monotonic() + timeout_s
    last = np.r_[client.camera.position, client.camera.wxyz]
    while time.monotonic() < deadline:
        time.sleep(0.4)
        now = np.r_[client.camera.position, client.camera.wxyz]
        if np.allclose(now, last, atol=1e-6):
            return client.camera
        last = now
    raise AssertionError(f"the camera did not settle within {timeout_s} s")


def drag_along_axis(
    page: Any, client: Any, gizmo: Any, axis: int, distance_m: float, steps: int = 12
) -> np.ndarray:
    """Drag the gizmo `distance_m` along its own axis `axis` (0 x, 1 y, 2 z). Returns the
    world direction (3,) of that axis."""
    R = Rotation.from_quat(np.asarray(gizmo.wxyz), scalar_first=True).as_matrix()
    direction = R[:, axis]
    origin = np.asarray(gizmo.position, dtype=float)
    grab = origin + direction * GIZMO_SCALE * GRAB_AT
    camera = settled_camera(client)
    box = page.locator("canvas").first.bounding_box()
    u0, v0 = project(camera, grab)
    u1, v1 = project(camera, grab + direction * distance_m)
    x0, y0 = box["x"] + u0 * box["width"], box["y"] + v0 * box["height"]
    x1, y1 = box["x"] + u1 * box["width"], box["y"] + v1 * box["height"]
    page.mouse.move(x0, y0)
    page.mouse.down()
    for i in range(1, steps + 1):
        page.mouse.move(x0 + (x1 - x0) * i / steps, y0 + (y1 - y0) * i / steps)
        time.sleep(0.04)
    page.mouse.up()
    return direction
