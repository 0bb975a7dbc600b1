"""AprilTags on the twin's target blocks, and frames rendered offscreen from its cameras.

`add_tags` edits the `MjSpec` from `sim.build_spec` before compiling: each face of each block
`"{arm}/{keypoint}_block"` (top and the four sides) gets a plane geom `"{arm}/{keypoint}_tag{i}"`
textured with a 36h11 tag generated at run time (white margin of half a cell, black square
8/9 of the face). The tag frame is the plane geom's frame (x right, y up as printed, z out).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.capture.camera import CameraModel
from sim.capture.errors import CaptureError
from sim.capture.pipeline import Frame
from sim.capture.tags import TAG_CELLS, TagMap, tag_image

# Face -> (outward normal, printed "up") in the block frame. The bottom face is never seen.
FACES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "top": ((0, 0, 1), (1, 0, 0)),
    "+x": ((1, 0, 0), (0, 0, 1)),
    "-x": ((-1, 0, 0), (0, 0, 1)),
    "+y": ((0, 1, 0), (0, 0, 1)),
    "-y": ((0, -1, 0), (0, 0, 1)),
}
_CELL_PX = 16
_MARGIN_PX = 8  # half a cell: a quiet zone the detector accepts, and a larger tag


@dataclass(frozen=True)
class TwinTags:
    """What `add_tags` put into the spec: one TagMap per arm, and each tag's geom name."""

    tag_maps: Mapping[str, TagMap]
    geoms: Mapping[int, str]


def _face_quat(normal: Sequence[float], up: Sequence[float]) -> np.ndarray:
    import mujoco

    z = np.asarray(normal, float)
    y = np.asarray(up, float)
    R = np.column_stack([np.cross(y, z), y, z])
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(9))
    return q


def add_tags(
    spec: Any,
    cell: Any,
    *,
    faces: Sequence[str] = tuple(FACES),
    first_id: int = 0,
) -> TwinTags:
    """Put tags on every block of every arm of `cell` in `spec` (an `mujoco.MjSpec`).

    Ids are given in order: arm, keypoint, face, from `first_id`. Returns the tag maps
    (keypoint = block centre, offset (0, 0, -half side) from every face).
    """
    import mujoco

    unknown = [f for f in faces if f not in FACES]
    if unknown or not faces:
        raise CaptureError(f"faces: must be among {list(FACES)}, got {list(faces)}", "faces")
    tag_id = first_id
    tag_maps: dict[str, TagMap] = {}
    geoms: dict[int, str] = {}
    for arm in cell.arms:
        ids: dict[int, str] = {}
        half = None
        for key in arm.keypoints:
            gname = f"{arm.name}/{key}_block"
            block = spec.geom(gname)
            if block is None:
                raise CaptureError(f"scene: no block geom {gname!r} in the spec", "spec")
            h = float(np.min(block.size[:3]))
            if half is not None and abs(h - half) > 1e-9:
                raise CaptureError("scene: blocks of one arm must have the same size", "spec")
            half = h
            body = block.parent
            for face in faces:
                normal, up = FACES[face]
                rgb = np.repeat(
                    np.pad(tag_image(tag_id, _CELL_PX, 0), _MARGIN_PX, constant_values=255)[
                        :, :, None
                    ],
                    3,
                    axis=2,
                )
                name = f"{arm.name}/{key}_tag{tag_id}"
                tex = spec.add_texture(
                    name=name,
                    type=mujoco.mjtTexture.mjTEXTURE_2D,
                    width=rgb.shape[1],
                    height=rgb.shape[0],
                    nchannel=3,
                )
                tex.data = np.ascontiguousarray(rgb).tobytes()
                mat = spec.add_material(name=name, specular=0.0, shininess=0.0, emission=0.4)
                mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
                # Slightly off the face so the block's own face cannot z-fight it.
                pos = np.asarray(block.pos, float) + (h + 2e-4) * np.asarray(normal, float)
                body.add_geom(
                    name=name,
                    type=mujoco.mjtGeom.mjGEOM_PLANE,
                    size=[h, h, 0.001],
                    pos=pos,
                    quat=_face_quat(normal, up),
                    material=name,
                    contype=0,
                    conaffinity=0,
                    group=0,
                    rgba=[1, 1, 1, 1],
                )
                ids[tag_id] = key
                geoms[tag_id] = name
                tag_id += 1
        if ids and half is not None:
            size = 2 * half * TAG_CELLS * _CELL_PX / (TAG_CELLS * _CELL_PX + 2 * _MARGIN_PX)
            tag_maps[arm.name] = TagMap.create(ids, size, (0.0, 0.0, -half))
    return TwinTags(tag_maps, geoms)


def twin_camera(
    model: Any,
    data: Any,
    camera: str,
    width: int,
    height: int,
    T_world_workspace: np.ndarray | None = None,
) -> CameraModel:
    """The exact pinhole model of MuJoCo camera `camera` at `width` x `height`.

    T_workspace_camera comes from the camera's current pose (data.cam_xpos / cam_xmat after
    mj_forward) and T_world_workspace (identity if None). MuJoCo cameras look along -z with y
    up; OpenCV's look along +z with y down.
    """
    import mujoco

    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        raise CaptureError(f"camera: the twin has no camera {camera!r}", "camera")
    if np.any(model.cam_sensorsize[cid] > 0):
        raise CaptureError(f"camera: {camera!r} uses sensorsize intrinsics (unsupported)", "camera")
    f = (height / 2.0) / np.tan(np.radians(model.cam_fovy[cid]) / 2.0)
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T_world_cam[:3, 3] = data.cam_xpos[cid]
    T_ws = np.eye(4) if T_world_workspace is None else np.asarray(T_world_workspace, float)
    return CameraModel.create(camera, K, (), width, height, np.linalg.inv(T_ws) @ T_world_cam)


def ensure_gl_backend() -> str:
    """Pick an offscreen GL backend if the caller has not: EGL if its library is there,
    else OSMesa. MuJoCo reads MUJOCO_GL when first imported, so this only helps before that
    (programs set it first thing; see docs/capture.md)."""
    import ctypes.util

    default = "egl" if ctypes.util.find_library("EGL") else "osmesa"
    return os.environ.setdefault("MUJOCO_GL", default)


def _offscreen_context() -> None:
    """Make MuJoCo's renderer use an offscreen GL context when it picked GLFW without a display.

    MuJoCo chooses its GL backend from MUJOCO_GL once, when first imported; a process that
    imported it before setting MUJOCO_GL (a test run importing other modules first, say)
    would get GLFW, which cannot open a context without a display. The renderer looks the
    context class up at construction, so pointing it at EGL (else OSMesa) then is enough.
    """
    from mujoco.rendering.classic import gl_context

    current = getattr(gl_context, "GLContext", None)
    if current is None or os.environ.get("DISPLAY"):
        return
    if not str(getattr(current, "__module__", "")).startswith("mujoco.glfw"):
        return
    try:
        from mujoco.egl import GLContext
    except (ImportError, RuntimeError, OSError):
        from mujoco.osmesa import GLContext
    gl_context.GLContext = GLContext


class TwinRenderer:
    """Offscreen renders of a compiled twin: fast settings (no MSAA, no shadows or
    reflections), which cost nothing in tag accuracy but ~10x in time on llvmpipe."""

    def __init__(self, model: Any, width: int, height: int) -> None:
        import mujoco

        ensure_gl_backend()
        _offscreen_context()
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
            model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        model.vis.quality.offsamples = 0
        self.model = model
        self.width, self.height = width, height
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    def render(self, data: Any, camera: str) -> np.ndarray:
        """(height, width, 3) RGB uint8 seen by `camera` in state `data`."""
        import mujoco

        self._renderer.update_scene(data, camera=camera)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return self._renderer.render().copy()

    def frame(self, data: Any, camera: str, T_world_workspace: np.ndarray | None = None) -> Frame:
        """A render of `camera` with its exact camera model in the workspace frame."""
        return Frame(
            self.render(data, camera),
            twin_camera(self.model, data, camera, self.width, self.height, T_world_workspace),
        )

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> TwinRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TwinCapture:
    """A tagged twin of `cell`, compiled once, rendered on demand (thread-safe).

    `frames(arm, cameras, ...)` renders the named scene cameras with every arm at the given
    joint positions (home when not given), each with its exact camera model in `arm`'s
    workspace frame; `tag_map(arm)` is the map of the tags on that arm's blocks.
    """

    def __init__(self, cell: Any) -> None:
        import mujoco

        from sim.scene import build_model, build_spec

        spec = build_spec(cell)
        self.cell = cell
        self.tags = add_tags(spec, cell)
        self.model = build_model(cell, spec)
        self._data = mujoco.MjData(self.model)
        self._home = self.model.key("home").id
        self._lock = threading.Lock()
        self.cameras = tuple(self.model.camera(i).name for i in range(self.model.ncam))

    def tag_map(self, arm: str) -> TagMap:
        if arm not in self.tags.tag_maps:
            raise CaptureError(f"robot: the twin has no tagged blocks for arm {arm!r}", "robot")
        return self.tags.tag_maps[arm]

    def frames(
        self,
        arm: str,
        cameras: Sequence[str],
        width: int = 1280,
        height: int = 960,
        joint_positions: Mapping[str, Sequence[float]] | None = None,
    ) -> list[Frame]:
        import mujoco

        names = [a.name for a in self.cell.arms]
        if arm not in names:
            raise CaptureError(f"robot: the twin has no arm {arm!r} (it has {names})", "robot")
        unknown = [c for c in cameras if c not in self.cameras]
        if unknown or not cameras:
            raise CaptureError(
                f"twin_camera: unknown camera {unknown[0] if unknown else None!r}; the twin "
                f"has {list(self.cameras)}",
                "twin_camera",
            )
        for label, v in (("width", width), ("height", height)):
            if not 16 <= int(v) <= 4096:
                raise CaptureError(f"{label}: must be in 16..4096 px, got {v}", label)
        T_world_ws = self.cell.arm(arm).T_world_workspace
        with self._lock:
            data = self._data
            mujoco.mj_resetDataKeyframe(self.model, data, self._home)
            for a in self.cell.arms:
                q = (joint_positions or {}).get(a.name)
                if q is None:
                    continue
                q = np.asarray(q, dtype=float)
                if q.shape != (len(a.joint_names),) or not np.all(np.isfinite(q)):
                    raise CaptureError(
                        f"joint_positions.{a.name}: need {len(a.joint_names)} finite numbers",
                        "joint_positions",
                    )
                for jname, value in zip(a.joint_names, q, strict=True):
                    data.qpos[self.model.joint(f"{a.name}/{jname}").qposadr[0]] = value
            mujoco.mj_forward(self.model, data)
            with TwinRenderer(self.model, int(width), int(height)) as r:
                return [r.frame(data, c, T_world_ws) for c in cameras]
