"""Images of tags at known poses, drawn with a homography (for tests and benchmarks)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.capture.camera import CameraModel
from sim.capture.tags import TAG_CELLS, tag_image


@dataclass(frozen=True)
class PlacedTag:
    """A tag of black-square side tag_size_m [m] at pose T_workspace_tag (4, 4)."""

    tag_id: int
    T_workspace_tag: np.ndarray
    tag_size_m: float


def draw_tags(
    camera: CameraModel,
    tags: Sequence[PlacedTag],
    *,
    background: int = 200,
    noise_std: float = 0.0,
    blur_px: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """(height, width) uint8 image of `tags` as seen by `camera` (pinhole, no distortion).

    Each tag is drawn with a one-cell white margin; noise_std adds Gaussian pixel noise and
    blur_px a Gaussian blur, to stand in for a real sensor.
    """
    import cv2

    img = np.full((camera.height, camera.width), background, dtype=np.float32)
    T_cam_ws = np.linalg.inv(camera.T_workspace_camera)
    cell_px = 16
    for tag in tags:
        tex = tag_image(tag.tag_id, cell_px=cell_px, margin_cells=1).astype(np.float32)
        n = tex.shape[0]
        half = tag.tag_size_m / 2.0 * (TAG_CELLS + 2) / TAG_CELLS
        corners_tag = np.array(
            [[-half, half, 0, 1], [half, half, 0, 1], [half, -half, 0, 1], [-half, -half, 0, 1]]
        )
        pc = (T_cam_ws @ tag.T_workspace_tag @ corners_tag.T).T[:, :3]
        if np.any(pc[:, 2] <= 0):
            continue
        uv = pc @ camera.K.T
        dst = (uv[:, :2] / uv[:, 2:3]).astype(np.float32)
        src = np.array(
            [[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], dtype=np.float32
        )
        H = cv2.getPerspectiveTransform(src, dst)
        size = (camera.width, camera.height)
        warped = cv2.warpPerspective(tex, H, size, flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(np.ones_like(tex), H, size, flags=cv2.INTER_AREA)
        img = img * (1 - mask) + warped
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise_std > 0:
        img = img + np.random.default_rng(seed).normal(0.0, noise_std, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def look_at(
    eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, 0, 1)
) -> np.ndarray:
    """(4, 4) T_workspace_camera of an OpenCV camera at `eye` looking at `target`."""
    eye_a, target_a = np.asarray(eye, float), np.asarray(target, float)
    z = target_a - eye_a
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye_a
    return T


def pinhole(
    name: str, width: int, height: int, fovy_deg: float, T_workspace_camera: np.ndarray
) -> CameraModel:
    """A distortion-free camera with square pixels and the given vertical field of view."""
    f = (height / 2.0) / np.tan(np.radians(fovy_deg) / 2.0)
    K = np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1]])
    return CameraModel.create(name, K, (), width, height, T_workspace_camera)
