"""`/cameras`: the camera registry (intrinsics, distortion, extrinsics per named camera)."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Response
from pydantic import BaseModel, ConfigDict, Field

from server import camera_store as cs
from server.errors import ConflictError, InvalidInputError
from server.routes.deps import ADMIN, AUTH, errors, services
from server.schemas import (
    EQUALS_PATH,
    PRINCIPAL_POINT,
    DistortionIn,
    IntrinsicsIn,
    Name,
    RigidIn,
    WholeInt,
)
from server.services import Services
from server.validation import MAX_ABS_POSITION_M, NAME_PATTERN
from sim.capture import CameraModel, CaptureError

router = APIRouter(prefix="/cameras", tags=["cameras"], dependencies=AUTH)
MAX_FOCAL_PX = 1e6  # the schema's bound on focal lengths, skew and distortion coefficients
CamName = Annotated[str, Path(pattern=NAME_PATTERN, description="Camera name.")]
Svc = Annotated[Services, Depends(services)]

Num = Annotated[float, Field(allow_inf_nan=False)]
_EXAMPLE = {
    "workspace": "left",
    "width": 1280,
    "height": 960,
    "K": [[831.4, 0, 639.5], [0, 831.4, 479.5], [0, 0, 1]],
    "dist": [],
    "T_workspace_camera": [[0, 1, 0, 0.6], [1, 0, 0, 0.3], [0, 0, -1, 2.2], [0, 0, 0, 1]],
}


class CameraIn(BaseModel):
    """A calibrated camera. K: 3x3 intrinsics [px] for width x height; dist: OpenCV
    distortion (0, 4, 5, 8, 12 or 14 numbers); T_workspace_camera: 4x4, maps points from the
    OpenCV camera frame (x right, y down, z forward) into the workspace frame [m]."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [_EXAMPLE],
            PRINCIPAL_POINT: {"K": "K", "width": "width", "height": "height"},
        },
    )
    name: Name | None = Field(
        None,
        description="If given, must equal the path's name.",
        json_schema_extra={EQUALS_PATH: "name"},
    )
    workspace: Name = Field(description="Workspace whose frame the extrinsics are in.")
    width: WholeInt = Field(gt=0, le=20000, description="Image width [px].")
    height: WholeInt = Field(gt=0, le=20000, description="Image height [px].")
    K: IntrinsicsIn = Field(description="3x3 intrinsics [px] (rows), or 9 numbers row-major.")
    dist: DistortionIn = Field(default_factory=list, description="Distortion coefficients.")
    T_workspace_camera: RigidIn = Field(
        description="4x4 camera pose in the workspace (rotation orthonormal, det +1)."
    )


class CameraCreateIn(CameraIn):
    __doc__ = CameraIn.__doc__
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [{"name": "overhead", **_EXAMPLE}],
            PRINCIPAL_POINT: {"K": "K", "width": "width", "height": "height"},
        },
    )
    name: Name = Field(description="The new camera's name.")  # type: ignore[assignment]


class CameraOut(BaseModel):
    name: str
    workspace: str
    width: int
    height: int
    K: list[list[float]]
    dist: list[float]
    T_workspace_camera: list[list[float]]
    updated_at: float = Field(description="UNIX time [s] of the last change.")

    @classmethod
    def of(cls, rec: cs.CameraRecord) -> CameraOut:
        d = rec.camera.to_dict()
        d.pop("name")
        return cls(name=rec.name, workspace=rec.workspace, updated_at=rec.updated_at, **d)


class CameraList(BaseModel):
    cameras: list[CameraOut]


def camera_model(name: str, body: Any) -> CameraModel:
    """Validate a camera body into a CameraModel (422 naming the field)."""
    for field in ("K", "T_workspace_camera"):
        no_booleans(getattr(body, field), field)
    try:
        cam = CameraModel.create(
            name, body.K, body.dist, body.width, body.height, body.T_workspace_camera
        )
    except CaptureError as exc:
        field = (exc.field or "").removeprefix("camera.") or None
        raise InvalidInputError(str(exc).removeprefix("camera."), field=field) from None
    check_camera_bounds(cam)
    return cam


def no_booleans(value: Any, field: str) -> None:
    # JSON true/false are not numbers (numpy would read them as 1 and 0).
    items = value if isinstance(value, list) else [value]
    for item in items:
        if isinstance(item, bool):
            raise InvalidInputError(f"{field}: must be numbers (got a boolean)", field=field)
        if isinstance(item, list):
            no_booleans(item, field)


def check_camera_bounds(cam: CameraModel, prefix: str = "") -> None:
    """The schema's bounds that CameraModel does not check itself, so that the server refuses
    exactly what the schema does (the constant entries exactly, not to a tolerance)."""
    K, T = cam.K, cam.T_workspace_camera
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise InvalidInputError(
            f"{prefix}K: the constant entries must be exactly 0 (below the diagonal) and 1"
            " (K[2][2])",
            field=f"{prefix}K",
        )
    if max(K[0, 0], K[1, 1], abs(K[0, 1])) > MAX_FOCAL_PX:
        raise InvalidInputError(
            f"{prefix}K: focal lengths and skew must be within {MAX_FOCAL_PX:g} px",
            field=f"{prefix}K",
        )
    if np.any(np.abs(cam.dist) > MAX_FOCAL_PX):
        raise InvalidInputError(
            f"{prefix}dist: coefficients must be within +-{MAX_FOCAL_PX:g}", field=f"{prefix}dist"
        )
    if np.any(np.abs(T[:3, 3]) > MAX_ABS_POSITION_M) or np.any(T[3] != [0, 0, 0, 1]):
        raise InvalidInputError(
            f"{prefix}T_workspace_camera: translation must be within +-{MAX_ABS_POSITION_M:g} m"
            " and the last row exactly [0, 0, 0, 1]",
            field=f"{prefix}T_workspace_camera",
        )


@router.get("", operation_id="list_cameras", responses=errors(422))
def list_cameras(
    svc: Svc,
    workspace: Annotated[
        str | None, Query(pattern=NAME_PATTERN, description="Only this workspace's cameras.")
    ] = None,
) -> CameraList:
    return CameraList(cameras=[CameraOut.of(r) for r in cs.list_cameras(svc.store, workspace)])


@router.post(
    "",
    status_code=201,
    operation_id="create_camera",
    dependencies=ADMIN,
    responses=errors(404, 409, 422),
)
def create_camera(body: CameraCreateIn, svc: Svc, response: Response) -> CameraOut:
    cam = camera_model(body.name, body)
    try:
        cs.get_camera(svc.store, body.name)
    except LookupError:
        rec, _ = cs.put_camera(svc.store, body.workspace, cam)
        response.headers["Location"] = f"/api/v1/cameras/{rec.name}"
        return CameraOut.of(rec)
    raise ConflictError(f"camera '{body.name}' already exists", field="name", code="duplicate")


@router.get("/{name}", operation_id="get_camera", responses=errors(404, 422))
def get_camera(name: CamName, svc: Svc) -> CameraOut:
    return CameraOut.of(cs.get_camera(svc.store, name))


@router.put(
    "/{name}",
    operation_id="put_camera",
    dependencies=ADMIN,
    responses={**errors(404, 422), 201: {"model": CameraOut, "description": "Created"}},
)
def put_camera(name: CamName, body: CameraIn, svc: Svc, response: Response) -> CameraOut:
    if body.name is not None and body.name != name:
        raise InvalidInputError(
            f"name: '{body.name}' differs from the path's '{name}'", field="name"
        )
    rec, created = cs.put_camera(svc.store, body.workspace, camera_model(name, body))
    response.status_code = 201 if created else 200
    return CameraOut.of(rec)


@router.delete(
    "/{name}",
    status_code=204,
    operation_id="delete_camera",
    dependencies=ADMIN,
    responses=errors(404, 422),
)
def delete_camera(name: CamName, svc: Svc) -> Response:
    cs.delete_camera(svc.store, name)
    return Response(status_code=204)
