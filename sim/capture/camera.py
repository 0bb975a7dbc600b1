"""Pinhole camera model (OpenCV conventions) with its extrinsics in a workspace frame."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.capture.errors import CaptureError

# OpenCV accepts 4, 5, 8, 12 or 14 distortion coefficients.
_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)


def _array(value: Any, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CaptureError(f"{field}: must be numbers ({exc})", field) from exc
    if not np.all(np.isfinite(arr)):
        raise CaptureError(f"{field}: must be finite numbers", field)
    return arr


def validate_rigid(T: Any, field: str, tol: float = 1e-6) -> np.ndarray:
    """Check a (4, 4) rigid transform (rotation orthonormal, det +1, last row 0 0 0 1)."""
    arr = _array(T, field)
    if arr.shape != (4, 4):
        raise CaptureError(f"{field}: must be a 4x4 matrix, got shape {list(arr.shape)}", field)
    R = arr[:3, :3]
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise CaptureError(f"{field}: last row must be [0, 0, 0, 1]", field)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise CaptureError(f"{field}: rotation part must be orthonormal with det +1", field)
    return arr


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera.

    K: (3, 3) intrinsics [px]; dist: (n,) OpenCV distortion coefficients, n in 0/4/5/8/12/14;
    width, height: image size [px] the intrinsics belong to; T_workspace_camera: (4, 4) maps
    points from the OpenCV camera frame (x right, y down, z forward) into the workspace frame.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    T_workspace_camera: np.ndarray

    @staticmethod
    def create(
        name: str,
        K: Any,
        dist: Any = (),
        width: int = 0,
        height: int = 0,
        T_workspace_camera: Any = None,
    ) -> CameraModel:
        """Validate and build (bad input raises CaptureError naming the field)."""
        if not isinstance(name, str) or not name.strip():
            raise CaptureError("camera.name: must be a non-empty string", "camera.name")
        K_arr = _array(K, "camera.K")
        if K_arr.size == 9 and K_arr.shape in ((9,), (3, 3)):
            K_arr = K_arr.reshape(3, 3)
        else:
            raise CaptureError(
                f"camera.K: intrinsics must be a 3x3 matrix, got shape {list(K_arr.shape)}",
                "camera.K",
            )
        fx, fy, cx, cy = K_arr[0, 0], K_arr[1, 1], K_arr[0, 2], K_arr[1, 2]
        if fx <= 0 or fy <= 0:
            raise CaptureError("camera.K: focal lengths K[0][0], K[1][1] must be > 0", "camera.K")
        if not np.allclose(K_arr[2], [0.0, 0.0, 1.0]) or K_arr[1, 0] != 0:
            raise CaptureError(
                "camera.K: must be upper triangular with last row [0, 0, 1]", "camera.K"
            )
        dist_arr = _array(dist, "camera.dist").reshape(-1)
        if dist_arr.size not in _DIST_LENGTHS:
            raise CaptureError(
                f"camera.dist: needs 0, 4, 5, 8, 12 or 14 coefficients, got {dist_arr.size}",
                "camera.dist",
            )
        for field, value in (("camera.width", width), ("camera.height", height)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
                raise CaptureError(f"{field}: must be a positive integer [px]", field)
        if not (0 < cx < width and 0 < cy < height):
            raise CaptureError("camera.K: principal point must lie inside the image", "camera.K")
        T = (
            np.eye(4)
            if T_workspace_camera is None
            else validate_rigid(T_workspace_camera, "camera.T_workspace_camera")
        )
        return CameraModel(name, K_arr, dist_arr, int(width), int(height), T)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> CameraModel:
        """Inverse of `to_dict` (keys name, K, dist, width, height, T_workspace_camera)."""
        if not isinstance(d, Mapping):
            raise CaptureError("camera: must be an object", "camera")
        missing = [k for k in ("name", "K", "width", "height") if k not in d]
        if missing:
            raise CaptureError(f"camera.{missing[0]}: required", f"camera.{missing[0]}")
        return CameraModel.create(
            d["name"],
            d["K"],
            d.get("dist", ()),
            d["width"],
            d["height"],
            d.get("T_workspace_camera"),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "width": self.width,
            "height": self.height,
            "T_workspace_camera": self.T_workspace_camera.tolist(),
        }

    def scaled_to(self, width: int, height: int) -> CameraModel:
        """The same camera at another resolution (same aspect ratio assumed)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return CameraModel(self.name, K, self.dist, width, height, self.T_workspace_camera)

    def project(self, points_workspace: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
        """(N, 3) workspace points -> (N, 2) pixels, with the distortion model."""
        import cv2

        p = np.atleast_2d(np.asarray(points_workspace, dtype=float))
        T_cam_ws = np.linalg.inv(self.T_workspace_camera)
        rvec, _ = cv2.Rodrigues(T_cam_ws[:3, :3])
        uv, _ = cv2.projectPoints(p, rvec, T_cam_ws[:3, 3], self.K, self.dist)
        return uv.reshape(-1, 2)
