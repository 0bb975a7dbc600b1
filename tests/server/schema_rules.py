"""The fuzz harness's side of the schema's `x-replica-*` rules (docs/api.md, "Rules JSON
Schema cannot state"): the rules the OpenAPI document declares beyond JSON Schema.

A generator that reads only JSON Schema makes "schema-valid" bodies that break a declared rule
(a random 4-vector is almost never a unit quaternion), which the server rightly refuses. Before
a positive case is sent, `before_call` projects its body onto every rule its body schema
declares, so "positive" means what the whole document says. The projection is keyed only on
the extension keywords (and `oneOf`), never on a route or a field name: a new body with
`x-replica-unit-norm` is honoured with no change here. `x-replica-shows-tags` (a capture
form's frames show a usable tag) is met by rendering the frames (docs/testing.md). Negative
cases are sent as generated.

Loaded by schemathesis as a hooks module (`SCHEMATHESIS_HOOKS=tests.server.schema_rules`) or
by importing it (the pytest fuzz tests).
"""

from __future__ import annotations

import atexit
import copy
import json
import math
import os
import shutil
import tempfile
from functools import cache
from typing import Any
from urllib.parse import quote

import numpy as np
import requests
import schemathesis
from schemathesis.core.parameters import ParameterLocation
from schemathesis.transport.serialization import Binary, contains_binary

from server.schemas import (
    DISTINCT,
    EQUALS_PATH,
    IN_BOX,
    OPTIONS_OF,
    PRINCIPAL_POINT,
    RIGID,
    SAME_PRESENCE,
    SHOWS_TAGS,
    UNIT_NORM,
)

__all__ = ["before_call", "project"]

_JSON_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "null": type(None),
}


def _resolve(schema: Any, root: dict[str, Any]) -> Any:
    while isinstance(schema, dict) and "$ref" in schema:
        node: Any = root
        for part in schema["$ref"].removeprefix("#/").split("/"):
            node = node[part]
        # OpenAPI 3.1: keywords beside a $ref apply as well (the capture form's oneOf and rule).
        siblings = {k: v for k, v in schema.items() if k != "$ref"}
        schema = {**node, **siblings} if siblings else node
    return schema


def _is_type(value: Any, name: str) -> bool:
    if name in ("number", "integer"):
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, _JSON_TYPES.get(name, object))


def _fits(schema: dict[str, Any], value: Any) -> bool:
    """A cheap structural test for picking the anyOf / oneOf branch a value belongs to."""
    kind = schema.get("type")
    if kind is not None and not any(_is_type(value, k) for k in np.atleast_1d(kind)):
        return False
    if isinstance(value, dict):
        if any(k not in value for k in schema.get("required", ())):
            return False
        props = schema.get("properties", {})
        for k, v in value.items():
            sub = props.get(k)
            if sub is False:
                return False
            counted = isinstance(sub, dict) and isinstance(v, list)
            if counted and not sub.get("minItems", 0) <= len(v) <= sub.get("maxItems", len(v)):
                return False
        if schema.get("additionalProperties") is False:
            return set(value) <= set(props)
    if isinstance(value, list) and "prefixItems" in schema:
        return len(value) == len(schema["prefixItems"])
    return True


def _unit_norm(value: Any) -> Any:
    norm = math.sqrt(sum(float(v) ** 2 for v in value))
    if norm < 1e-6:
        return [1.0, 0.0, 0.0, 0.0]
    return [float(v) / norm for v in value]


def _rigid(value: Any) -> Any:
    rows = [list(r) for r in value]
    R = np.array([r[:3] for r in rows[:3]], dtype=float)
    U, _, Vt = np.linalg.svd(R)
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    R = np.clip(U @ Vt, -1.0, 1.0)
    for i in range(3):
        rows[i][:3] = [float(x) for x in R[i]]
    return rows


def _inside(v: float, size: float) -> float:
    return float(v) if 0 < v < size else size / 2.0


def _principal_point(names: dict[str, str], body: dict[str, Any]) -> None:
    K, w, h = body.get(names["K"]), body.get(names["width"]), body.get(names["height"])
    if not isinstance(K, list) or not _is_type(w, "number") or not _is_type(h, "number"):
        return
    if len(K) == 3 and all(isinstance(r, list) and len(r) == 3 for r in K):
        K[0][2], K[1][2] = _inside(K[0][2], w), _inside(K[1][2], h)
    elif len(K) == 9:
        K[2], K[5] = _inside(K[2], w), _inside(K[5], h)


def _distinct(names: list[str], body: dict[str, Any]) -> None:
    seen: set[Any] = set()
    for name in names:
        v = body.get(name)
        if isinstance(v, str) and v in seen:
            # Change the last character: the name pattern allows any letter or digit there.
            body[name] = v[:-1] + ("a" if v[-1] != "a" else "b")
        seen.add(body.get(name))


def _same_presence(names: list[str], items: list[Any]) -> None:
    for name in names:
        given = [isinstance(it, dict) and it.get(name) is not None for it in items]
        if any(given) and not all(given):
            for it in items:
                if isinstance(it, dict):
                    it.pop(name, None)


def _get(base_url: str, *segments: str) -> Any:
    """GET /api/v1/<segments> as the run's account (REPLICA_FUZZ_AUTHORIZATION, the
    Authorization value): the JSON answer, or None when it is not 200."""
    origin = base_url.split("/api/")[0].rstrip("/")
    auth = os.environ.get("REPLICA_FUZZ_AUTHORIZATION", "")
    path = "/".join(quote(str(s), safe="") for s in segments)
    r = requests.get(f"{origin}/api/v1/{path}", headers={"Authorization": auth}, timeout=30)
    return r.json() if r.status_code == 200 else None


@cache
def _arms(base_url: str) -> dict[str, dict[str, Any]]:
    """Each role's arm, as GET /api/v1/cell answers (the rule's own source: box and reach)."""
    cell = _get(base_url, "cell")
    if cell is None:
        raise RuntimeError(f"GET {base_url}/cell failed")
    return {a["role"]: a for a in cell["arms"]}


def _in_box(value: list[Any], arm: dict[str, Any]) -> list[float]:
    """Into the box, then towards the shoulder until even a flange pointing straight away
    from it is within reach (|flange - shoulder| <= |p - shoulder| + flange_behind_tcp_m)."""
    lo, hi = (np.asarray(arm["box"][k], dtype=float) for k in ("lo", "hi"))
    p = np.clip(np.asarray(value, dtype=float), lo, hi)
    reach = arm["reach"]
    shoulder = np.asarray(reach["shoulder"], dtype=float)
    room = reach["reach_m"] - reach["flange_behind_tcp_m"] - 1e-3
    d = float(np.linalg.norm(p - shoulder))
    if d > room > 0:
        p = shoulder + (p - shoulder) * (room / d)
    if np.any(p < lo) or np.any(p > hi):
        p = np.clip(p, lo, hi)  # a box mostly out of reach: the nearest box point
    return [float(v) for v in p]


# --- x-replica-shows-tags: frames that show a usable tag, rendered for the case ---------------
_SIDE_RANGE_PX = (240, 1280)  # a camera the harness can render a tag for
_DEFAULT_SIZE_PX = (640, 480)
_MAX_CAMERA_OFFSET_M = 20.0  # keeps camera + tag distance + offset inside +-100 m
_MAX_TAG_DISTANCE_M = 40.0
_MAX_TAG_OFFSET_M = 10.0


def _number(v: Any) -> bool:
    return _is_type(v, "number")


def _clamp(v: float, lo: float, hi: float) -> float:
    return float(min(max(v, lo), hi))


def _visible_camera(params: dict[str, Any]) -> None:
    """camera_params moved to a camera a tag can be rendered for: a pinhole (no distortion,
    no skew) of 240..1280 px a side, focal lengths 0.5..2 x the width, the principal point in
    the middle 60 % of the image, within 20 m of the workspace origin."""
    w, h = params.get("width"), params.get("height")
    if w is None and h is None:
        w, h = _DEFAULT_SIZE_PX  # the server takes the image's size: leave them out
    elif not (
        _number(w)
        and _number(h)
        and all(_SIDE_RANGE_PX[0] <= v <= _SIDE_RANGE_PX[1] for v in (w, h))
    ):
        w, h = _DEFAULT_SIZE_PX
        params["width"], params["height"] = w, h
    w, h = int(w), int(h)
    K = params.get("K")
    flat = isinstance(K, list) and len(K) == 9
    rows = [K[0:3], K[3:6], K[6:9]] if flat else K
    try:
        fx, cx, fy, cy = rows[0][0], rows[0][2], rows[1][1], rows[1][2]
    except (IndexError, KeyError, TypeError):
        fx = cx = fy = cy = 0
    fx = _clamp(fx if _number(fx) else w, 0.5 * w, 2 * w)
    fy = _clamp(fy if _number(fy) else w, 0.5 * w, 2 * w)
    cx = float(cx) if _number(cx) and 0.2 * w < cx < 0.8 * w else w / 2.0
    cy = float(cy) if _number(cy) and 0.2 * h < cy < 0.8 * h else h / 2.0
    K = [[fx, 0.0, cx], [0, fy, cy], [0, 0, 1]]
    params["K"] = [v for r in K for v in r] if flat else K
    params["dist"] = []
    T = params.get("T_workspace_camera")
    if isinstance(T, list) and len(T) == 4 and all(isinstance(r, list) for r in T[:3]):
        for r in T[:3]:
            if len(r) == 4 and _number(r[3]):
                r[3] = _clamp(r[3], -_MAX_CAMERA_OFFSET_M, _MAX_CAMERA_OFFSET_M)


def _camera_model(params: dict[str, Any], name: str) -> Any:
    from sim.capture import CameraModel

    w, h = params.get("width") or _DEFAULT_SIZE_PX[0], params.get("height") or _DEFAULT_SIZE_PX[1]
    return CameraModel.create(
        name, params["K"], params.get("dist", []), int(w), int(h), params["T_workspace_camera"]
    )


def _tag_map_of(part: Any) -> dict[str, Any] | None:
    """The `tag_map` part moved so its keypoints stay inside +-100 m (offset within 10 m)."""
    if not isinstance(part, dict) or not isinstance(part.get("tags"), dict) or not part["tags"]:
        return None
    offset = part.get("offset_m")
    if isinstance(offset, list):
        part["offset_m"] = [
            _clamp(v, -_MAX_TAG_OFFSET_M, _MAX_TAG_OFFSET_M) if _number(v) else v for v in offset
        ]
    return part


def _render(cam: Any, tag_map: dict[str, Any]) -> np.ndarray:
    """(h, w) uint8: the tag map's first tag facing `cam` on the ray through the image
    centre, its black square ~30 % of the image's shorter side (closer for a large tag), seen
    through the camera's distortion."""
    import cv2

    from sim.capture import PlacedTag, draw_tags

    tag_id = int(next(iter(tag_map["tags"])))
    size = float(tag_map["tag_size_m"])
    w, h = cam.width, cam.height
    pinhole = type(cam)(cam.name, cam.K, np.zeros(0), w, h, cam.T_workspace_camera)
    ray = np.linalg.solve(cam.K, [w / 2.0, h / 2.0, 1.0])
    ray /= np.linalg.norm(ray)
    f = (cam.K[0, 0] + cam.K[1, 1]) / 2.0
    d = min(f * size * 1.25 / (0.3 * min(w, h)), _MAX_TAG_DISTANCE_M)
    z = -ray  # out of the tag, towards the camera
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    T_cam_tag = np.eye(4)
    T_cam_tag[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T_cam_tag[:3, 3] = ray * d
    T = cam.T_workspace_camera @ T_cam_tag
    # No noise: a flat PNG is a few kB, so even 32 frames stay under max_body_bytes (1 MiB).
    img = draw_tags(pinhole, [PlacedTag(tag_id, T, size)])
    if cam.dist.size and np.any(cam.dist):
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        pts = np.stack([xs, ys], -1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(pts, cam.K, cam.dist, P=cam.K).reshape(h, w, 2)
        und = und.astype(np.float32)
        img = cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderValue=200)
    return img


def _png(img: np.ndarray) -> Binary:
    """A PNG file part, as schemathesis holds one: a `Binary` (a str, so the case still
    validates against `format: binary`; raw bytes would make it count as negative)."""
    import cv2

    ok, buf = cv2.imencode(".png", img)
    assert ok
    return Binary(buf.tobytes())


@cache
def _scratch() -> str:
    path = tempfile.mkdtemp(prefix="replica-fuzz-frames-")
    atexit.register(shutil.rmtree, path, True)
    return path


def _video(frames: list[np.ndarray]) -> str:
    """An MJPG .avi of `frames` in a scratch folder on this machine (the server's: the fuzz
    runs against a local `replica serve`)."""
    import cv2

    fd, path = tempfile.mkstemp(suffix=".avi", dir=_scratch())
    os.close(fd)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def _stored_cameras(names: list[Any], base_url: str) -> list[Any] | None:
    from sim.capture import CameraModel

    cams = []
    for name in names:
        rec = _get(base_url, "cameras", name) if isinstance(name, str) else None
        if rec is None:
            return None  # unknown: the server answers 404 whatever the frames
        cam = CameraModel.create(
            name, rec["K"], rec["dist"], rec["width"], rec["height"], rec["T_workspace_camera"]
        )
        scale = _SIDE_RANGE_PX[1] / max(cam.width, cam.height)
        if scale < 1:  # the same camera at a size worth rendering (the server rescales)
            cam = cam.scaled_to(max(1, round(cam.width * scale)), max(1, round(cam.height * scale)))
        cams.append(cam)
    return cams


def _shows_tags(
    names: dict[str, str], body: dict[str, Any], path: dict[str, Any], base_url: str
) -> None:
    """Give a capture form frames that show a usable tag of its tag map, as its camera sees
    them: rendered images, a video file for a stream, or the twin cameras that see the
    workspace robot's blocks (docs/api.md, `x-replica-shows-tags`)."""
    workspace = path.get(names["workspace"])
    if not isinstance(workspace, str):
        return
    if body.get(names["twin_camera"]) is not None:
        ws = _get(base_url, "workspaces", workspace)
        if ws is None:
            return  # 404
        robot = ws["robot"]
        body[names["twin_camera"]] = [f"{robot}/overhead", f"{robot}/front"]
        body.pop(names["tag_map"], None)  # the twin shows its own tags
        for key in (names["width"], names["height"]):
            if _number(body.get(key)):
                body[key] = int(_clamp(body[key], 640, _SIDE_RANGE_PX[1]))
        return
    tag_map = _tag_map_of(body.get(names["tag_map"]))
    if tag_map is None:
        tag_map = _get(base_url, "workspaces", workspace, "tags")
        if tag_map is None:
            return  # no workspace (404) or no tag map (409)
    stream = body.get(names["stream"]) is not None
    params = body.get(names["camera_params"])
    if isinstance(params, dict):
        _visible_camera(params)
        cams = [_camera_model(params, "upload")]
    else:
        given = body.get(names["camera"])
        if not isinstance(given, list) or not given:
            return
        if stream:  # a stream's frames are all from one camera here
            given = body[names["camera"]] = given[:1]
        cams = _stored_cameras(given, base_url)
        if cams is None:
            return
    frames = [_render(c, tag_map) for c in cams]
    if stream:
        body[names["stream"]] = _video(frames)
    else:
        images = body.get(names["image"])
        n = len(images) if isinstance(images, list) and images and len(cams) == 1 else 1
        body[names["image"]] = [_png(f) for f in frames] * n


def project(
    schema: Any, value: Any, root: dict[str, Any], path: dict[str, Any], base_url: str = ""
) -> Any:
    """`value` moved onto every `x-replica-*` rule `schema` (and its parts) declares."""
    schema = _resolve(schema, root)
    if not isinstance(schema, dict):
        return value
    for key in ("anyOf", "oneOf"):
        branches = [_resolve(b, root) for b in schema.get(key, ())]
        fit = next((b for b in branches if _fits(b, value)), None)
        if fit is None and isinstance(value, dict):
            # schemathesis's examples phase fills every property's example, across the
            # branches of a form's oneOf: keep the first branch whose required parts are
            # given, without the parts it forbids (`"properties": {"stream": false}`).
            for b in branches:
                if all(k in value for k in b.get("required", ())):
                    for k, sub in b.get("properties", {}).items():
                        if sub is False or (isinstance(sub, dict) and sub.get("maxItems") == 0):
                            value.pop(k, None)
                    if _fits(b, value):
                        fit = b
                        break
        if fit is not None:
            value = project(fit, value, root, path, base_url)
    for branch in schema.get("allOf", ()):
        value = project(branch, value, root, path, base_url)
    if EQUALS_PATH in schema and value is not None and schema[EQUALS_PATH] in path:
        value = path[schema[EQUALS_PATH]]
    if OPTIONS_OF in schema and isinstance(value, dict):
        # Each method has its own keyword options (docs/api.md); none is always valid.
        value = {}
    if UNIT_NORM in schema and isinstance(value, list) and value:
        value = _unit_norm(value)
    if RIGID in schema and isinstance(value, list) and len(value) == 4:
        value = _rigid(value)
    if IN_BOX in schema and isinstance(value, list) and len(value) == 3 and base_url:
        arm = _arms(base_url).get(schema[IN_BOX])
        if arm is not None:
            value = _in_box(value, arm)
    if SAME_PRESENCE in schema and isinstance(value, list):
        _same_presence(schema[SAME_PRESENCE], value)
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for k in list(value):
            if k in props:
                value[k] = project(props[k], value[k], root, path, base_url)
        if PRINCIPAL_POINT in schema:
            _principal_point(schema[PRINCIPAL_POINT], value)
        if DISTINCT in schema:
            _distinct(schema[DISTINCT], value)
        if SHOWS_TAGS in schema and base_url:
            _shows_tags(schema[SHOWS_TAGS], value, path, base_url)
    elif isinstance(value, list):
        prefix = schema.get("prefixItems")
        for i, item in enumerate(value):
            sub = prefix[i] if prefix and i < len(prefix) else schema.get("items")
            if sub is not None:
                value[i] = project(sub, item, root, path, base_url)
    return value


def _body_schema(case: Any) -> Any:
    for body in case.operation.body:
        if body.media_type == case.media_type:
            return body.definition.get("schema")
    return None


def before_call(ctx: Any, case: Any, kwargs: dict[str, Any]) -> None:
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive:
        return
    if not isinstance(case.body, dict | list):
        return
    if any(c.mode.is_negative for c in (meta.components or {}).values()):
        return
    schema = _body_schema(case)
    if schema is None:
        return
    # schemathesis bundles a body's schema: its refs point into its own `x-bundled`.
    root = {**case.operation.schema.raw_schema, "x-bundled": schema.get("x-bundled", {})}
    base_url = case.operation.schema.get_base_url()
    path = dict(case.path_parameters or {})
    # A copy: schemathesis may derive later cases from this one's generated values.
    case.body = project(schema, copy.deepcopy(case.body), root, path, base_url)
    if contains_binary(case.body) and case._meta is not None and valid(schema, root, case.body):
        # schemathesis revalidates a body a hook changed, but counts any body holding files as
        # invalid (jsonschema-rs cannot read bytes), which would relabel the case negative.
        # Validated here instead, file parts as the strings `format: binary` describes; a
        # projection off the schema is still relabelled (tests/server/test_schema_rules.py).
        case._meta.clear_dirty(ParameterLocation.BODY)
        case._sync_validated_hashes()


def valid(schema: dict[str, Any], root: dict[str, Any], body: Any) -> bool:
    """`body` (Binary file parts read as the empty strings they are) against `schema`."""
    import jsonschema_rs

    full = {**schema, "components": root.get("components", {}), "x-bundled": root["x-bundled"]}
    return jsonschema_rs.Draft202012Validator(full).is_valid(json.loads(json.dumps(body)))


# A global hook: registered only when schemathesis loads this module as its hooks module, so
# importing `project` (tests/server/test_schema_rules.py) leaves the in-process fuzz alone.
if os.environ.get("SCHEMATHESIS_HOOKS") == __name__:
    schemathesis.hook(before_call)
