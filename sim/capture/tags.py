"""AprilTag 36h11 markers: the dictionary, generated tag images, and tag-to-keypoint maps."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.capture.errors import CaptureError

TAG_FAMILY = "36h11"
# 6x6 data bits plus a one-bit black border on each side.
TAG_CELLS = 8
N_TAG_IDS = 587


def tag_dictionary() -> Any:
    """The OpenCV dictionary of AprilTag 36h11."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)


def tag_image(tag_id: int, cell_px: int = 16, margin_cells: int = 1) -> np.ndarray:
    """A printable tag: (S, S) uint8 with S = (8 + 2 margin_cells) cell_px.

    The black square (the tag's measured size) spans the central 8 cells; the white margin
    around it is the quiet zone detection needs.
    """
    import cv2

    if not 0 <= int(tag_id) < N_TAG_IDS:
        raise CaptureError(f"tag_id: must be in [0, {N_TAG_IDS - 1}], got {tag_id}", "tag_id")
    if cell_px < 1 or margin_cells < 0:
        raise CaptureError("cell_px must be >= 1 and margin_cells >= 0", "cell_px")
    marker = cv2.aruco.generateImageMarker(tag_dictionary(), int(tag_id), TAG_CELLS * cell_px)
    m = margin_cells * cell_px
    return np.pad(marker, m, constant_values=255)


@dataclass(frozen=True)
class TagMap:
    """Which tag marks which keypoint of one workspace.

    keypoints: tag id -> keypoint name (several tags may mark one keypoint, e.g. one on each
    face of a block); tag_size_m: side of the black square [m].
    offset_m: (3,) keypoint position in the tag frame (x right, y up, z out of the tag),
    the same for every tag, e.g. (0, 0, -h/2) for tags on the faces of a cube of side h whose
    centre is the keypoint.
    """

    keypoints: Mapping[int, str]
    tag_size_m: float
    offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def create(keypoints: Mapping[Any, str], tag_size_m: float, offset_m: Any = None) -> TagMap:
        """Validate and build (bad input raises CaptureError naming the field)."""
        if not isinstance(keypoints, Mapping) or not keypoints:
            raise CaptureError(
                "tag_map.keypoints: must map at least one tag id to a keypoint name",
                "tag_map.keypoints",
            )
        clean: dict[int, str] = {}
        for raw_id, name in keypoints.items():
            try:
                tag_id = int(raw_id)
            except (TypeError, ValueError) as exc:
                raise CaptureError(
                    f"tag_map.keypoints: tag id {raw_id!r} is not an integer", "tag_map.keypoints"
                ) from exc
            if not 0 <= tag_id < N_TAG_IDS or str(tag_id) != str(raw_id).strip():
                raise CaptureError(
                    f"tag_map.keypoints: tag id {raw_id!r} must be an integer in "
                    f"[0, {N_TAG_IDS - 1}] (AprilTag {TAG_FAMILY})",
                    "tag_map.keypoints",
                )
            if not isinstance(name, str) or not name.strip():
                raise CaptureError(
                    f"tag_map.keypoints: tag {tag_id} needs a non-empty keypoint name",
                    "tag_map.keypoints",
                )
            clean[tag_id] = name
        try:
            size = float(tag_size_m)
        except (TypeError, ValueError) as exc:
            raise CaptureError(
                "tag_map.tag_size_m: must be a number [m]", "tag_map.tag_size_m"
            ) from exc
        if not np.isfinite(size) or not 0.001 <= size <= 2.0:
            raise CaptureError(
                f"tag_map.tag_size_m: must be in [0.001, 2] m, got {tag_size_m}",
                "tag_map.tag_size_m",
            )
        offset = np.zeros(3) if offset_m is None else np.asarray(offset_m, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise CaptureError("tag_map.offset_m: must be 3 finite numbers [m]", "tag_map.offset_m")
        return TagMap(dict(sorted(clean.items())), size, offset)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> TagMap:
        if not isinstance(d, Mapping):
            raise CaptureError("tag_map: must be an object", "tag_map")
        if "tag_size_m" not in d:
            raise CaptureError("tag_map.tag_size_m: required", "tag_map.tag_size_m")
        return TagMap.create(d.get("keypoints", {}), d["tag_size_m"], d.get("offset_m"))

    def tags_of(self, keypoint: str) -> tuple[int, ...]:
        """Ids of the tags marking `keypoint`."""
        return tuple(i for i, name in self.keypoints.items() if name == keypoint)

    @property
    def keypoint_names(self) -> tuple[str, ...]:
        """Distinct keypoint names, in order of their first tag id."""
        return tuple(dict.fromkeys(self.keypoints.values()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "keypoints": {str(k): v for k, v in self.keypoints.items()},
            "tag_size_m": self.tag_size_m,
            "offset_m": self.offset_m.tolist(),
        }
