"""One capture: frames -> detections -> poses -> checks -> fused keypoints of one workspace."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from sim.capture.camera import CameraModel
from sim.capture.detect import detect_tags, to_gray
from sim.capture.errors import CaptureError
from sim.capture.fusion import Observation, fuse_observations, observation
from sim.capture.pose import TagPose, estimate_tag_pose
from sim.capture.tags import TagMap

# Rejection reasons (stable strings: clients may switch on them).
TOO_SMALL = "too_small"
TOO_OBLIQUE = "too_oblique"
HIGH_REPROJECTION_ERROR = "high_reprojection_error"
BEHIND_CAMERA = "behind_camera"
OUTLIER = "outlier"
REASONS = (TOO_SMALL, TOO_OBLIQUE, HIGH_REPROJECTION_ERROR, BEHIND_CAMERA, OUTLIER)


@dataclass(frozen=True)
class Frame:
    """One image and the camera that took it. image: (H, W[, C]) uint8."""

    image: np.ndarray
    camera: CameraModel


@dataclass(frozen=True)
class CaptureConfig:
    """Acceptance thresholds of one capture.

    min_side_px: shortest tag side in the image; max_view_angle_deg: largest angle between a
    tag's normal and the line of sight; max_reprojection_px: largest RMS corner residual;
    outlier_floor_m, outlier_sigmas: see `fusion.fuse_observations`.
    """

    min_side_px: float = 12.0
    max_view_angle_deg: float = 75.0
    max_reprojection_px: float = 2.0
    outlier_floor_m: float = 0.005
    outlier_sigmas: float = 4.0

    def __post_init__(self) -> None:
        for name in (
            "min_side_px",
            "max_view_angle_deg",
            "max_reprojection_px",
            "outlier_floor_m",
            "outlier_sigmas",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
                raise CaptureError(f"{name}: must be a positive number, got {value!r}", name)
        if self.max_view_angle_deg >= 90:
            raise CaptureError("max_view_angle_deg: must be below 90", "max_view_angle_deg")


@dataclass(frozen=True)
class TagReport:
    """One expected tag: detections (sightings over all frames), used (sightings that passed
    the checks and the outlier test), rejections (reason -> count), wxyz ((4,) mean tag
    orientation in the workspace frame, None if unused), reprojection_error_px (mean RMS
    corner residual of its sightings, NaN if unseen)."""

    tag_id: int
    keypoint: str
    detections: int
    used: int
    rejections: Mapping[str, int]
    wxyz: np.ndarray | None
    reprojection_error_px: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "tag_id": self.tag_id,
            "keypoint": self.keypoint,
            "detections": self.detections,
            "used": self.used,
            "rejections": dict(self.rejections),
            "wxyz": None if self.wxyz is None else self.wxyz.tolist(),
            "reprojection_error_px": _num(self.reprojection_error_px),
        }


@dataclass(frozen=True)
class KeypointReport:
    """One expected keypoint: position_m ((3,) fused, workspace frame [m], None if not
    captured), detections / used summed over its tags, rejections (reason -> count),
    spread_m (largest distance of a used sighting to the result), sigma_m (predicted
    standard deviation of the result)."""

    keypoint: str
    tag_ids: tuple[int, ...]
    detections: int
    used: int
    rejections: Mapping[str, int]
    position_m: np.ndarray | None
    spread_m: float
    sigma_m: float

    @property
    def captured(self) -> bool:
        return self.position_m is not None

    def to_dict(self) -> dict[str, Any]:
        return {
            "keypoint": self.keypoint,
            "tag_ids": list(self.tag_ids),
            "detections": self.detections,
            "used": self.used,
            "rejections": dict(self.rejections),
            "position_m": None if self.position_m is None else self.position_m.tolist(),
            "spread_m": _num(self.spread_m),
            "sigma_m": _num(self.sigma_m),
        }


@dataclass(frozen=True)
class CaptureResult:
    """Keypoints captured in one workspace.

    keypoints: name -> (3,) [m] workspace frame; reports: one per expected keypoint; tags:
    one per expected tag; missing: expected keypoints not captured (never seen, or every
    sighting rejected); unknown_ids: detected ids the tag map does not know.
    """

    keypoints: Mapping[str, np.ndarray]
    reports: tuple[KeypointReport, ...]
    tags: tuple[TagReport, ...]
    missing: tuple[str, ...]
    unknown_ids: tuple[int, ...]
    n_frames: int
    poses: tuple[TagPose, ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "keypoints": {k: v.tolist() for k, v in self.keypoints.items()},
            "reports": [r.to_dict() for r in self.reports],
            "tags": [t.to_dict() for t in self.tags],
            "missing": list(self.missing),
            "unknown_ids": list(self.unknown_ids),
            "n_frames": self.n_frames,
        }


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _check_frame(frame: Any, index: int) -> tuple[np.ndarray, CameraModel]:
    if not isinstance(frame, Frame):
        raise CaptureError(f"frames[{index}]: must be a Frame", f"frames[{index}]")
    field_ = "image" if index == 0 else f"frames[{index}].image"
    gray = to_gray(frame.image, field_)
    h, w = gray.shape
    cam = frame.camera
    if not isinstance(cam, CameraModel):
        raise CaptureError(f"frames[{index}].camera: must be a CameraModel", "camera")
    if (w, h) != (cam.width, cam.height):
        if abs(w / h - cam.width / cam.height) > 1e-3:
            raise CaptureError(
                f"{field_}: image is {w}x{h} px but camera '{cam.name}' is calibrated for "
                f"{cam.width}x{cam.height} (another aspect ratio)",
                field_,
            )
        cam = cam.scaled_to(w, h)
    return gray, cam


def _reason(pose: TagPose, config: CaptureConfig) -> str | None:
    if pose.T_camera_tag[2, 3] <= 0:
        return BEHIND_CAMERA
    if pose.side_px < config.min_side_px:
        return TOO_SMALL
    if np.degrees(pose.view_angle_rad) > config.max_view_angle_deg:
        return TOO_OBLIQUE
    if not pose.reprojection_error_px <= config.max_reprojection_px:
        return HIGH_REPROJECTION_ERROR
    return None


def capture_keypoints(
    frames: Sequence[Frame], tag_map: TagMap, config: CaptureConfig | None = None
) -> CaptureResult:
    """Detect, check and fuse the tags of `tag_map` over `frames` (any mix of cameras).

    Raises CaptureError when there is no frame, an image is unusable, no tag at all is
    detected, or every detected id is unknown to the tag map. Tags that are seen but
    rejected are reported with their reasons, and their keypoints listed in `missing`.
    """
    config = config or CaptureConfig()
    if not isinstance(tag_map, TagMap):
        raise CaptureError("tag_map: must be a TagMap", "tag_map")
    frames = list(frames)
    if not frames:
        raise CaptureError("frames: need at least one image", "frames")
    checked = [_check_frame(f, i) for i, f in enumerate(frames)]

    counts: Counter[int] = Counter()
    unknown: set[int] = set()
    sightings: dict[int, list[tuple[TagPose, CameraModel]]] = {i: [] for i in tag_map.keypoints}
    for gray, cam in checked:
        for det in detect_tags(gray):
            counts[det.tag_id] += 1
            if det.tag_id not in tag_map.keypoints:
                unknown.add(det.tag_id)
                continue
            sightings[det.tag_id].append((estimate_tag_pose(det, cam, tag_map.tag_size_m), cam))
    if not counts:
        where = f"in any of the {len(frames)} frames" if len(frames) > 1 else "in the image"
        raise CaptureError(f"image: no AprilTag 36h11 marker found {where}", "image")
    if not any(sightings.values()):
        raise CaptureError(
            f"image: detected tag ids {sorted(unknown)} are not in the tag map "
            f"(it knows ids {sorted(tag_map.keypoints)})",
            "image",
        )

    offset_h = np.append(tag_map.offset_m, 1.0)
    offset_len = float(np.linalg.norm(tag_map.offset_m))
    tag_rejections: dict[int, Counter[str]] = {i: Counter() for i in tag_map.keypoints}
    tag_good: dict[int, list[TagPose]] = {i: [] for i in tag_map.keypoints}
    # keypoint -> [(tag id, pose, observation)]
    per_keypoint: dict[str, list[tuple[int, TagPose, Observation]]] = {
        n: [] for n in tag_map.keypoint_names
    }
    for tag_id, views in sightings.items():
        for pose, cam in views:
            reason = _reason(pose, config)
            if reason is not None:
                tag_rejections[tag_id][reason] += 1
                continue
            p = (pose.T_workspace_tag @ offset_h)[:3]
            obs = observation(
                p,
                cam.T_workspace_camera[:3, 3],
                float(np.sqrt(cam.K[0, 0] * cam.K[1, 1])),
                pose.side_px,
                pose.reprojection_error_px,
                offset_len,
            )
            per_keypoint[tag_map.keypoints[tag_id]].append((tag_id, pose, obs))

    keypoints: dict[str, np.ndarray] = {}
    reports: list[KeypointReport] = []
    for name, items in per_keypoint.items():
        ids = tag_map.tags_of(name)
        position, spread, sigma = None, float("nan"), float("nan")
        if items:
            fused = fuse_observations(
                [o for _, _, o in items],
                floor_m=config.outlier_floor_m,
                max_sigmas=config.outlier_sigmas,
            )
            for (tag_id, pose, _), ok in zip(items, fused.inliers, strict=True):
                if ok:
                    tag_good[tag_id].append(pose)
                else:
                    tag_rejections[tag_id][OUTLIER] += 1
            position, spread, sigma = fused.position, fused.spread_m, fused.sigma_m
            keypoints[name] = position
        rejections: Counter[str] = Counter()
        for i in ids:
            rejections.update(tag_rejections[i])
        reports.append(
            KeypointReport(
                name,
                ids,
                sum(counts[i] for i in ids),
                sum(len(tag_good[i]) for i in ids),
                dict(rejections),
                position,
                spread,
                sigma,
            )
        )
    tags: list[TagReport] = []
    for tag_id, name in tag_map.keypoints.items():
        good = tag_good[tag_id]
        wxyz = None
        if good:
            q = Rotation.from_matrix(np.array([p.T_workspace_tag[:3, :3] for p in good]))
            wxyz = q.mean().as_quat(scalar_first=True)
            wxyz = -wxyz if wxyz[0] < 0 else wxyz
        seen = [p for p, _ in sightings[tag_id]]
        reproj = float(np.mean([p.reprojection_error_px for p in seen])) if seen else float("nan")
        tags.append(
            TagReport(
                tag_id, name, counts[tag_id], len(good), dict(tag_rejections[tag_id]), wxyz, reproj
            )
        )
    missing = tuple(n for n in tag_map.keypoint_names if n not in keypoints)
    all_poses = tuple(p for views in sightings.values() for p, _ in views)
    return CaptureResult(
        keypoints,
        tuple(reports),
        tuple(tags),
        missing,
        tuple(sorted(unknown)),
        len(frames),
        all_poses,
    )
