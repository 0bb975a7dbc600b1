"""Pose of a square tag from its four corners (cv2.solvePnP, SOLVEPNP_IPPE_SQUARE)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.capture.camera import CameraModel
from sim.capture.detect import TagDetection


@dataclass(frozen=True)
class TagPose:
    """A tag's pose as seen by one camera in one frame.

    T_camera_tag, T_workspace_tag: (4, 4); the tag frame has x right, y up (as printed) and z
    out of the printed face. reprojection_error_px: RMS corner reprojection error [px];
    side_px: shortest side of the corner quadrilateral [px]; view_angle_rad: angle between
    the tag's +z and the direction to the camera (0: seen head-on); T_workspace_tag_alt,
    reprojection_error_alt_px: IPPE's other solution (None / inf when there is none).
    """

    tag_id: int
    T_camera_tag: np.ndarray
    T_workspace_tag: np.ndarray
    reprojection_error_px: float
    side_px: float
    view_angle_rad: float
    T_workspace_tag_alt: np.ndarray | None = None
    reprojection_error_alt_px: float = float("inf")


def tag_object_points(tag_size_m: float) -> np.ndarray:
    """(4, 3) corners in the tag frame, in the order SOLVEPNP_IPPE_SQUARE requires."""
    h = tag_size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


def estimate_tag_pose(detection: TagDetection, camera: CameraModel, tag_size_m: float) -> TagPose:
    """Pose of `detection` given the camera and the tag's black-square side [m].

    IPPE gives the two poses a square can have from four corners (mirror tilts about the
    line of sight); the better one is `T_camera_tag`, the other is kept as
    `T_workspace_tag_alt` with its residual: close residuals flag an ambiguous tilt.
    """
    import cv2

    obj = tag_object_points(tag_size_m)
    img = detection.corners_px.reshape(4, 1, 2).astype(np.float64)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error:
        n = 0
    sols = []
    for i in range(int(n)):
        T = _transform(rvecs[i], tvecs[i])
        if not np.all(np.isfinite(T)):
            continue
        proj, _ = cv2.projectPoints(obj, rvecs[i], tvecs[i], camera.K, camera.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - detection.corners_px) ** 2, 1))))
        sols.append((err, T))
    sols.sort(key=lambda e: e[0])
    if sols:
        err, T_camera_tag = sols[0]
    else:
        err, T_camera_tag = float("inf"), np.eye(4)
    alt = sols[1] if len(sols) > 1 else None
    R = T_camera_tag[:3, :3]
    sides = np.linalg.norm(detection.corners_px - np.roll(detection.corners_px, -1, 0), axis=1)
    t = T_camera_tag[:3, 3]
    to_camera = -t / max(np.linalg.norm(t), 1e-12)
    cos_view = float(np.clip(R[:, 2] @ to_camera, -1.0, 1.0))
    return TagPose(
        tag_id=detection.tag_id,
        T_camera_tag=T_camera_tag,
        T_workspace_tag=camera.T_workspace_camera @ T_camera_tag,
        reprojection_error_px=err,
        side_px=float(sides.min()),
        view_angle_rad=float(np.arccos(cos_view)),
        T_workspace_tag_alt=None if alt is None else camera.T_workspace_camera @ alt[1],
        reprojection_error_alt_px=float("inf") if alt is None else alt[0],
    )
