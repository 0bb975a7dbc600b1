"""`/workspaces/{name}/capture` and `/workspaces/{name}/tags`: AprilTag keypoint capture.

A capture takes one or more uploaded images (or frames from a device / stream URL, or
renders of the MuJoCo twin's cameras), the camera that took each (a stored camera by name,
or its parameters as JSON), and the workspace's tag map; it sets the captured keypoints
(source `apriltag`) in one transaction, which marks the maps fitted from them stale.
`dry_run=true` reports what would change and stores nothing. Every bad input is a 422
naming the field; the keypoints are then untouched.
"""

from __future__ import annotations

import json
import os
import threading
from typing import Annotated, Any

from fastapi import APIRouter, Depends, File, Form, Path, Query, Request, Response, UploadFile
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, WithJsonSchema

from server import camera_store as cs
from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.routes.cameras import check_camera_bounds, no_booleans
from server.routes.deps import ADMIN, AUTH, errors, services
from server.schemas import (
    PRINCIPAL_POINT,
    SHOWS_TAGS,
    TAG_ID_PATTERN,
    DistortionIn,
    ImageSide,
    IntrinsicsIn,
    Name,
    RigidIn,
    documented_as,
)
from server.services import Services
from server.validation import NAME_PATTERN
from sim.capture import (
    CameraModel,
    CaptureConfig,
    CaptureError,
    Frame,
    TagMap,
    capture_keypoints,
    decode_image,
    read_frames,
)

router = APIRouter(prefix="/workspaces", tags=["capture"], dependencies=AUTH)
WsName = Annotated[
    str, Path(pattern=NAME_PATTERN, description="Workspace name.", examples=["left"])
]
Svc = Annotated[Services, Depends(services)]
Num = Annotated[float, Field(allow_inf_nan=False)]
MAX_FRAMES = 32
# Tagged twins for `twin_camera` captures, one per cell object (compiling one takes ~1 s).
_TWINS: dict[int, tuple[Any, Any]] = {}
_TWINS_LOCK = threading.Lock()


# tag maps --------------------------------------------------------------------------------
TagIds = Annotated[
    dict[Annotated[str, Field(pattern=TAG_ID_PATTERN)], Name],
    Field(min_length=1, max_length=587, json_schema_extra={"additionalProperties": False}),
]
TagSize = Annotated[float, Field(allow_inf_nan=False, ge=0.001, le=2.0)]
Offset = Annotated[list[Num], Field(min_length=3, max_length=3)]


class TagMapIn(BaseModel):
    """Which AprilTag (36h11 id) marks which keypoint; several tags may mark one keypoint."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "tag_size_m": 0.0356,
                    "offset_m": [0.0, 0.0, -0.02],
                    "tags": {"0": "red", "1": "blue", "2": "green", "3": "yellow"},
                }
            ]
        },
    )
    # Documented tightly; checked by TagMap.create, whose messages name the problem.
    tags: Annotated[dict[str, Any], documented_as(TagIds)] = Field(
        description="Tag id (as a string) -> keypoint name."
    )
    tag_size_m: Annotated[Num, documented_as(TagSize)] = Field(
        description="Side of the tag's black square [m]."
    )
    offset_m: Annotated[list[Num], documented_as(Offset)] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0],
        description="Keypoint in each tag's frame (x right, y up, z out of the tag) [m].",
    )


class TagMapOut(BaseModel):
    workspace: str
    tags: dict[str, str]
    tag_size_m: float
    offset_m: list[float]

    @classmethod
    def of(cls, workspace: str, tm: TagMap) -> TagMapOut:
        return cls(
            workspace=workspace,
            tags={str(k): v for k, v in tm.keypoints.items()},
            tag_size_m=tm.tag_size_m,
            offset_m=tm.offset_m.tolist(),
        )


class CameraParamsIn(BaseModel):
    """A capture's inline camera (the `camera_params` part, JSON): as a stored camera, less
    name and workspace; width and height default to the image's size."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={PRINCIPAL_POINT: {"K": "K", "width": "width", "height": "height"}},
    )
    K: IntrinsicsIn
    dist: DistortionIn = Field(default_factory=list)
    width: ImageSide | None = Field(None, description="Image width [px].")
    height: ImageSide | None = Field(None, description="Image height [px].")
    T_workspace_camera: RigidIn


def _form(schema: dict[str, Any], **extra: Any) -> Any:
    """A form part documented as what the server reads: a multipart form has no null, so an
    absent part is the only "none"."""
    return WithJsonSchema({**schema, **extra})


_NAME_LIST = {"type": "array", "items": TypeAdapter(Name).json_schema(), "maxItems": MAX_FRAMES}
_FORM_PARTS = ("image", "camera", "camera_params", "tag_map", "stream", "n_frames")
_FORM_PARTS += ("twin_camera", "width", "height")
_SOURCES = ("image", "stream", "twin_camera")
_CAMERAS = ("camera", "camera_params")


_LISTS = ("image", "camera", "twin_camera")  # parts that may be given several times


def _only(*given: str) -> dict[str, Any]:
    """A branch of the form's oneOf: these parts given, the other sources and cameras not.

    On the wire an empty list is no part at all, so a list part counts as given with at
    least one item and as left out with none (the item counts are said here, not on the
    properties, which would make `camera: []` "invalid" though it is sent as no part)."""
    # Every part is named in each branch, so that the branch's additionalProperties (which
    # sees only its own `properties`) refuses unknown parts, as the server does.
    props: dict[str, Any] = {p: True for p in _FORM_PARTS}
    for p in (*_SOURCES, *_CAMERAS):
        if p in _LISTS:
            props[p] = {"minItems": 1} if p in given else {"maxItems": 0}
        elif p not in given:
            props[p] = False
    return {"required": list(given), "properties": props, "additionalProperties": False}


# Frames come from exactly one source (images, a stream, the twin's cameras); images and a
# stream need exactly one of camera / camera_params, the twin brings its own cameras.
FORM_ONE_OF = [
    _only("twin_camera"),
    *(_only(src, cam) for src in ("image", "stream") for cam in _CAMERAS),
]
# JSON parts: the part's text is a JSON document of this schema (declared by `encoding`).
CAPTURE_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "oneOf": FORM_ONE_OF,
                    "examples": [{"twin_camera": ["left_arm/overhead", "left_arm/front"]}],
                    # The parts (and the path parameter) the rule is about, by role.
                    SHOWS_TAGS: {
                        "workspace": "name",
                        **{p: p for p in (*_SOURCES, *_CAMERAS, "tag_map", "width", "height")},
                    },
                },
                "encoding": {
                    "camera_params": {"contentType": "application/json"},
                    "tag_map": {"contentType": "application/json"},
                },
            }
        },
    }
}


def _tag_map(tags: Any, size: Any, offset: Any) -> TagMap:
    try:
        tm = TagMap.create(tags, size, offset)
    except CaptureError as exc:
        raise InvalidInputError(
            str(exc).replace("tag_map.keypoints", "tags").removeprefix("tag_map."),
            field=(exc.field or "").replace("tag_map.keypoints", "tags").removeprefix("tag_map."),
        ) from None
    from server.validation import check_name

    for tag_id, name in tm.keypoints.items():
        check_name(name, f"tags.{tag_id}")
    return tm


@router.get("/{name}/tags", operation_id="get_tag_map", responses=errors(404, 422))
def get_tag_map(name: WsName, svc: Svc) -> TagMapOut:
    tm = cs.get_tag_map(svc.store, name)
    if tm is None:
        raise NotFoundError(f"workspace '{name}' has no tag map", field="name")
    return TagMapOut.of(name, tm)


@router.put(
    "/{name}/tags", operation_id="put_tag_map", dependencies=ADMIN, responses=errors(404, 422)
)
def put_tag_map(name: WsName, body: TagMapIn, svc: Svc) -> TagMapOut:
    tm = _tag_map(body.tags, body.tag_size_m, body.offset_m)
    return TagMapOut.of(name, cs.put_tag_map(svc.store, name, tm))


@router.delete(
    "/{name}/tags",
    status_code=204,
    operation_id="delete_tag_map",
    dependencies=ADMIN,
    responses=errors(404, 422),
)
def delete_tag_map(name: WsName, svc: Svc) -> Response:
    cs.delete_tag_map(svc.store, name)
    return Response(status_code=204)


# capture ---------------------------------------------------------------------------------
class KeypointChangeOut(BaseModel):
    name: str
    position: list[float] = Field(description="Captured position [m], workspace frame.")
    previous: list[float] | None = Field(description="Stored position before, None if new.")
    previous_source: str | None
    change_m: float | None = Field(description="Distance moved [m], None if new.")


class CaptureOut(BaseModel):
    """What a capture found and what it changed (or, with dry_run, would change)."""

    workspace: str
    dry_run: bool
    applied: bool = Field(description="True when the keypoints were stored.")
    revision: int = Field(description="Workspace revision after the capture (or would be).")
    stale_maps: list[int] = Field(description="Maps of this workspace stale after it.")
    changes: list[KeypointChangeOut]
    missing: list[str] = Field(description="Expected keypoints not captured.")
    unknown_ids: list[int] = Field(description="Detected tag ids not in the tag map.")
    n_frames: int
    keypoints: list[dict[str, Any]] = Field(
        description="Per keypoint: detections, used, rejections by reason, spread_m, sigma_m."
    )
    tags: list[dict[str, Any]] = Field(
        description="Per tag: detections, used, rejections, wxyz, reprojection_error_px."
    )


def _json_form(raw: str, field: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{field}: not valid JSON ({exc.msg})", field=field) from None


def _inline_camera(raw: str, width: int, height: int) -> CameraModel:
    d = _json_form(raw, "camera_params")
    if not isinstance(d, dict):
        raise InvalidInputError("camera_params: must be a JSON object", field="camera_params")
    extra = sorted(set(d) - {"K", "dist", "width", "height", "T_workspace_camera"})
    if extra:
        raise InvalidInputError(
            f"camera_params.{extra[0]}: unknown field", field=f"camera_params.{extra[0]}"
        )
    if "K" not in d:
        raise InvalidInputError(
            "camera_params.K: required (3x3 intrinsics [px])", field="camera_params.K"
        )
    if "T_workspace_camera" not in d:
        raise InvalidInputError(
            "camera_params.T_workspace_camera: required (4x4 camera pose in the workspace)",
            field="camera_params.T_workspace_camera",
        )
    for key in ("K", "T_workspace_camera"):
        no_booleans(d[key], f"camera_params.{key}")
    try:
        CameraParamsIn.model_validate(d)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(["camera_params", *(str(p) for p in first["loc"])])
        raise InvalidInputError(f"{where}: {first['msg']}", field=where) from None
    try:
        cam = CameraModel.create(
            "upload",
            d["K"],
            d.get("dist", []),
            d.get("width", width),
            d.get("height", height),
            d["T_workspace_camera"],
        )
    except CaptureError as exc:
        raise InvalidInputError(
            str(exc).replace("camera.", "camera_params.", 1),
            field=(exc.field or "camera").replace("camera", "camera_params", 1),
        ) from None
    check_camera_bounds(cam, "camera_params.")
    return cam


def _images(image: list[UploadFile] | None, stream: str | None, n_frames: int) -> list[Any]:
    if image and stream:
        raise InvalidInputError(
            "image: give either image files or a stream, not both", field="image"
        )
    try:
        if stream:
            src: int | str = int(stream) if stream.strip().isdigit() else stream.strip()
            if isinstance(src, str) and "://" not in src and not os.path.isfile(src):
                raise InvalidInputError(
                    f"stream: {src!r} is neither a device index, a file nor a URL",
                    field="stream",
                )
            return read_frames(src, n_frames=n_frames, timeout_s=10.0)
        if not image:
            raise InvalidInputError(
                "image: required (one or more image files, or a stream)", field="image"
            )
        if len(image) > MAX_FRAMES:
            raise InvalidInputError(
                f"image: at most {MAX_FRAMES} frames per capture", field="image"
            )
        out = []
        for i, f in enumerate(image):
            out.append(decode_image(f.file.read(), "image" if i == 0 else f"image[{i}]"))
        return out
    except CaptureError as exc:
        # read_frames names its argument `source`; here that is the `stream` field.
        if exc.field == "source":
            raise InvalidInputError(
                str(exc).replace("source:", "stream:", 1), field="stream"
            ) from None
        raise InvalidInputError(str(exc), field=exc.field) from None


def _twin_frames(
    svc: Services, robot: str, cameras: list[str], width: int, height: int
) -> tuple[list[Frame], TagMap]:
    """Render the twin's cameras with the arms where the loop has them (home without one)."""
    from sim.capture import TwinCapture

    # Keyed by the runtime's cell object (the settings' cell, with or without a loop).
    key = svc.runtime.cell
    with _TWINS_LOCK:
        entry = _TWINS.get(id(key))
        if entry is None or entry[0] is not key:
            entry = (key, TwinCapture(key))
            _TWINS[id(key)] = entry
    twin = entry[1]
    joints = None
    loop = svc.runtime.loop
    if loop is not None:
        snap = loop.snapshot()
        joints = {
            n: r.joint_positions for n, r in snap.robots.items() if r.joint_positions is not None
        }
    try:
        frames = twin.frames(robot, cameras, width, height, joints)
        return frames, twin.tag_map(robot)
    except CaptureError as exc:
        if exc.field == "robot":
            # The stored workspace's robot is not an arm of the twin: state, not the form.
            raise ConflictError(str(exc), field="robot", code="not_a_twin_arm") from None
        raise InvalidInputError(str(exc), field=exc.field) from None


async def known_parts(request: Request) -> None:
    """Refuse an unknown part (as unknown JSON fields are) and an empty text part (`stream=`):
    the form parser would drop the one and read the other as a part left out, so `stream=`
    with `twin_camera` would pass where the schema's minLength refuses it. (Starlette caches
    the parsed form: this reads the one the route gets.)"""
    form = await request.form()
    for key, value in form.multi_items():
        if key not in _FORM_PARTS:
            raise InvalidInputError(f"{key}: unknown part", field=key)
        if value == "":
            raise InvalidInputError(f"{key}: empty part (leave the part out instead)", field=key)


@router.post(
    "/{name}/capture",
    operation_id="capture_keypoints",
    dependencies=[*ADMIN, Depends(known_parts)],
    responses=errors(404, 409, 422),
    openapi_extra={"description": __doc__, **CAPTURE_OPENAPI},
)
def capture(
    name: WsName,
    svc: Svc,
    image: Annotated[
        list[UploadFile] | None,
        _form(
            {
                "type": "array",
                "items": {"type": "string", "format": "binary"},
                "maxItems": MAX_FRAMES,
            }
        ),
        File(description="One or more images (PNG, JPEG, ...): frames fused into one capture."),
    ] = None,
    camera: Annotated[
        list[str] | None,
        _form(_NAME_LIST),
        Form(
            description="Stored camera name: one for every image, or one per image in order "
            "(frames from several cameras are fused into one capture)."
        ),
    ] = None,
    camera_params: Annotated[
        str | None,
        _form(TypeAdapter(CameraParamsIn).json_schema()),
        Form(
            description='JSON {"K": 3x3, "dist": [...], "T_workspace_camera": 4x4, '
            '"width", "height"} (width/height default to the image size).'
        ),
    ] = None,
    tag_map: Annotated[
        str | None,
        _form(TypeAdapter(TagMapIn).json_schema()),
        Form(description="JSON tag map for this capture only (as PUT .../tags)."),
    ] = None,
    stream: Annotated[
        str | None,
        _form({"type": "string", "minLength": 1, "maxLength": 2048}),
        Form(description="Camera device index or stream URL instead of images."),
    ] = None,
    n_frames: Annotated[int, Form(ge=1, le=MAX_FRAMES, description="Frames from a stream.")] = 5,
    twin_camera: Annotated[
        list[str] | None,
        _form({"type": "array", "items": {"type": "string", "minLength": 1}}),
        Form(
            description="Instead of images: render these cameras of the MuJoCo twin (e.g. "
            "`left_arm/overhead`), arms where the loop has them; the tag map "
            "defaults to the twin's own tags for the workspace's robot."
        ),
    ] = None,
    width: Annotated[int, Form(ge=16, le=4096, description="Twin render width [px].")] = 1280,
    height: Annotated[int, Form(ge=16, le=4096, description="Twin render height [px].")] = 960,
    dry_run: Annotated[bool, Query(description="Report what would change; store nothing.")] = False,
) -> CaptureOut:
    ws = svc.workspaces.get(name)  # 404 before any work
    if twin_camera and (image or stream or camera or camera_params):
        raise InvalidInputError(
            "twin_camera: renders the twin; give no image, stream, camera or camera_params",
            field="twin_camera",
        )
    if not twin_camera and bool(camera) == (camera_params is not None):
        raise InvalidInputError(
            "camera: give exactly one of camera (a stored camera's name) or camera_params",
            field="camera",
        )
    if tag_map is not None:
        d = _json_form(tag_map, "tag_map")
        if not isinstance(d, dict):
            raise InvalidInputError("tag_map: must be a JSON object", field="tag_map")
        try:
            body = TagMapIn.model_validate(d)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(["tag_map", *(str(p) for p in first["loc"])])
            raise InvalidInputError(f"{where}: {first['msg']}", field=where) from None
        tm = _tag_map(body.tags, body.tag_size_m, body.offset_m)
    elif twin_camera:
        tm = None  # the twin's own tags, below
    else:
        tm = cs.get_tag_map(svc.store, name)
        if tm is None:
            # The request is well formed; the stored state lacks what it relies on (409).
            raise ConflictError(
                f"tag_map: workspace '{name}' has no tag map (PUT /api/v1/workspaces/{name}/tags"
                " first, or pass tag_map)",
                field="tag_map",
                code="no_tag_map",
            )
    if twin_camera:
        frames, twin_tags = _twin_frames(svc, ws.robot, list(twin_camera), width, height)
        tm = tm or twin_tags
        images = [f.image for f in frames]
        cams = [f.camera for f in frames]
        return _run(svc, name, images, cams, tm, dry_run)
    cams: list[CameraModel] = []
    for cam_name in camera or ():
        rec = cs.get_camera(svc.store, cam_name)
        if rec.workspace != name:
            raise ConflictError(
                f"camera: '{cam_name}' is registered for workspace '{rec.workspace}', whose"
                f" frame its extrinsics are in, not '{name}'",
                field="camera",
                code="other_workspace",
            )
        cams.append(rec.camera)
    images = _images(image, stream, n_frames)
    if camera_params is not None:
        h, w = images[0].shape[:2]
        cams = [_inline_camera(camera_params, w, h)]
    if len(cams) == 1:
        cams = cams * len(images)
    elif len(cams) != len(images):
        raise InvalidInputError(
            f"camera: {len(cams)} cameras for {len(images)} images (give one, or one per image)",
            field="camera",
        )
    return _run(svc, name, images, cams, tm, dry_run)


def _run(
    svc: Services, name: str, images: list[Any], cams: list[CameraModel], tm: TagMap, dry_run: bool
) -> CaptureOut:
    try:
        frames = [Frame(img, c) for img, c in zip(images, cams, strict=True)]
        result = capture_keypoints(frames, tm, CaptureConfig())
    except CaptureError as exc:
        raise InvalidInputError(str(exc), field=exc.field) from None
    if not result.keypoints:
        why = "; ".join(
            f"{r.keypoint}: "
            + (", ".join(f"{k} x{v}" for k, v in r.rejections.items()) or "not seen")
            for r in result.reports
        )
        raise InvalidInputError(f"image: no usable tag ({why})", field="image")
    applied = cs.apply_keypoints(svc.store, name, result.keypoints, dry_run=dry_run)
    return CaptureOut(
        workspace=name,
        dry_run=dry_run,
        applied=not dry_run,
        revision=applied.revision,
        stale_maps=list(applied.stale_maps),
        changes=[
            KeypointChangeOut(
                name=c.name,
                position=list(c.position),
                previous=None if c.previous is None else list(c.previous),
                previous_source=c.previous_source,
                change_m=c.change_m,
            )
            for c in applied.changes
        ],
        missing=list(result.missing),
        unknown_ids=list(result.unknown_ids),
        n_frames=result.n_frames,
        keypoints=[r.to_dict() for r in result.reports],
        tags=[t.to_dict() for t in result.tags],
    )
