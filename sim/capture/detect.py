"""Find AprilTag 36h11 markers in an image (cv2.aruco)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.capture.errors import CaptureError
from sim.capture.refine import refine_corners
from sim.capture.tags import tag_dictionary


@dataclass(frozen=True)
class TagDetection:
    """One marker in one image.

    corners_px: (4, 2) image corners [px] of the black square in the tag's own order
    (top-left, top-right, bottom-right, bottom-left as the tag is printed).
    """

    tag_id: int
    corners_px: np.ndarray


def to_gray(image: Any, field: str = "image") -> np.ndarray:
    """(H, W) uint8 from a (H, W), (H, W, 3) or (H, W, 4) uint8 array."""
    import cv2

    if not isinstance(image, np.ndarray):
        raise CaptureError(f"{field}: must be an image array, got {type(image).__name__}", field)
    if image.dtype != np.uint8:
        raise CaptureError(f"{field}: pixels must be uint8, got {image.dtype}", field)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        # Channel order hardly matters for black-on-white markers.
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        gray = cv2.cvtColor(image, code)
    else:
        raise CaptureError(
            f"{field}: must be (H, W), (H, W, 3) or (H, W, 4), got shape {list(image.shape)}",
            field,
        )
    if min(gray.shape) < 16:
        raise CaptureError(f"{field}: too small ({gray.shape[1]}x{gray.shape[0]} px)", field)
    return np.ascontiguousarray(gray)


_local = threading.local()


def _detector() -> Any:
    # One detector per thread: the server runs captures in a thread pool.
    det = getattr(_local, "detector", None)
    if det is None:
        det = _local.detector = _make_detector()
    return det


def _make_detector() -> Any:
    import cv2

    params = cv2.aruco.DetectorParameters()
    # Corners are refined by our own edge fit (sim.capture.refine), so none here.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    return cv2.aruco.ArucoDetector(tag_dictionary(), params)


def detect_tags(image: Any) -> tuple[TagDetection, ...]:
    """Every 36h11 marker in `image`, sorted by id (ids may repeat if a tag is seen twice)."""
    gray = to_gray(image)
    corners, ids, _ = _detector().detectMarkers(gray)
    if ids is None:
        return ()
    found = [
        TagDetection(int(i), refine_corners(gray, np.asarray(c, dtype=float).reshape(4, 2)))
        for c, i in zip(corners, ids.reshape(-1), strict=True)
    ]
    return tuple(sorted(found, key=lambda d: d.tag_id))
