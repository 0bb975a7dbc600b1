"""AprilTag keypoint capture: detection, pose, multi-frame fusion, sources, twin renders.

Detection, pose and fusion need numpy, scipy and OpenCV only; MuJoCo is used by the twin
functions (`add_tags`, `TwinRenderer`, `TwinCapture`, `twin_camera`). OpenCV and MuJoCo
are imported inside the functions that use them, not with this package.
"""

from sim.capture.camera import CameraModel, validate_rigid
from sim.capture.detect import TagDetection, detect_tags, to_gray
from sim.capture.errors import CaptureError
from sim.capture.fusion import Fused, Observation, fuse_observations, observation
from sim.capture.pipeline import (
    BEHIND_CAMERA,
    HIGH_REPROJECTION_ERROR,
    OUTLIER,
    REASONS,
    TOO_OBLIQUE,
    TOO_SMALL,
    CaptureConfig,
    CaptureResult,
    Frame,
    KeypointReport,
    TagReport,
    capture_keypoints,
)
from sim.capture.pose import TagPose, estimate_tag_pose, tag_object_points
from sim.capture.refine import refine_corners
from sim.capture.sources import decode_image, read_frames
from sim.capture.synthetic import PlacedTag, draw_tags, look_at, pinhole
from sim.capture.tags import N_TAG_IDS, TAG_CELLS, TAG_FAMILY, TagMap, tag_dictionary, tag_image
from sim.capture.twin import (
    FACES,
    TwinCapture,
    TwinRenderer,
    TwinTags,
    add_tags,
    ensure_gl_backend,
    twin_camera,
)

__all__ = [
    "BEHIND_CAMERA",
    "FACES",
    "HIGH_REPROJECTION_ERROR",
    "N_TAG_IDS",
    "OUTLIER",
    "REASONS",
    "TAG_CELLS",
    "TAG_FAMILY",
    "TOO_OBLIQUE",
    "TOO_SMALL",
    "CameraModel",
    "CaptureConfig",
    "CaptureError",
    "CaptureResult",
    "Frame",
    "Fused",
    "KeypointReport",
    "Observation",
    "PlacedTag",
    "TagDetection",
    "TagMap",
    "TagPose",
    "TagReport",
    "TwinCapture",
    "TwinRenderer",
    "TwinTags",
    "add_tags",
    "capture_keypoints",
    "decode_image",
    "detect_tags",
    "draw_tags",
    "ensure_gl_backend",
    "estimate_tag_pose",
    "fuse_observations",
    "look_at",
    "observation",
    "pinhole",
    "read_frames",
    "refine_corners",
    "tag_dictionary",
    "tag_image",
    "tag_object_points",
    "to_gray",
    "twin_camera",
    "validate_rigid",
]
