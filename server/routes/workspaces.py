"""`/workspaces`: the keypoint registry."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Response
from pydantic import BaseModel, ConfigDict, Field

from server.errors import InvalidInputError
from server.routes.deps import ADMIN, AUTH, errors, services
from server.schemas import (
    EQUALS_PATH,
    KeypointIn,
    Name,
    NamedKeypointIn,
    WorkspaceIn,
    WorkspaceList,
    WorkspaceOut,
)
from server.services import Services
from server.validation import NAME_PATTERN

router = APIRouter(prefix="/workspaces", tags=["workspaces"], dependencies=AUTH)
WsName = Annotated[str, Path(pattern=NAME_PATTERN, description="Workspace name.")]
KpName = Annotated[str, Path(pattern=NAME_PATTERN, description="Keypoint name.")]
Svc = Annotated[Services, Depends(services)]


class WorkspaceReplaceIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "robot": "right_arm",
                    "frame": "world",
                    "keypoints": [{"name": "red", "position": [0.5, 0.2, 1.2]}],
                }
            ]
        },
    )
    name: Name | None = Field(
        None,
        description="If given, must equal the path's name.",
        json_schema_extra={EQUALS_PATH: "name"},
    )
    robot: Name
    frame: Name = "world"
    keypoints: list[NamedKeypointIn] = Field(default_factory=list, max_length=1000)


def _dump(kps: list[NamedKeypointIn]) -> list[dict]:
    return [k.model_dump() for k in kps]


@router.get("", operation_id="list_workspaces", responses=errors())
def list_workspaces(svc: Svc) -> WorkspaceList:
    return WorkspaceList(workspaces=[WorkspaceOut.of(w) for w in svc.workspaces.list()])


@router.post(
    "",
    status_code=201,
    operation_id="create_workspace",
    dependencies=ADMIN,
    responses=errors(409, 422),
)
def create_workspace(body: WorkspaceIn, svc: Svc, response: Response) -> WorkspaceOut:
    ws = svc.workspaces.create(body.name, body.robot, body.frame, _dump(body.keypoints))
    response.headers["Location"] = f"/api/v1/workspaces/{ws.name}"
    return WorkspaceOut.of(ws)


@router.get("/{name}", operation_id="get_workspace", responses=errors(404, 422))
def get_workspace(name: WsName, svc: Svc) -> WorkspaceOut:
    return WorkspaceOut.of(svc.workspaces.get(name))


@router.put(
    "/{name}", operation_id="replace_workspace", dependencies=ADMIN, responses=errors(404, 409, 422)
)
def replace_workspace(name: WsName, body: WorkspaceReplaceIn, svc: Svc) -> WorkspaceOut:
    if body.name is not None and body.name != name:
        raise InvalidInputError(
            f"name: '{body.name}' differs from the path's '{name}' (workspaces are not renamed)",
            field="name",
        )
    ws = svc.workspaces.replace(name, body.robot, body.frame, _dump(body.keypoints))
    return WorkspaceOut.of(ws)


@router.delete(
    "/{name}",
    status_code=204,
    operation_id="delete_workspace",
    dependencies=ADMIN,
    responses=errors(404, 409, 422),
)
def delete_workspace(
    name: WsName,
    svc: Svc,
    cascade: Annotated[bool, Query(description="Also delete the maps that use it.")] = False,
) -> Response:
    svc.workspaces.delete(name, cascade=cascade)
    return Response(status_code=204)


@router.put(
    "/{name}/keypoints/{keypoint}",
    operation_id="upsert_keypoint",
    dependencies=ADMIN,
    responses={**errors(404, 409, 422), 201: {"model": WorkspaceOut, "description": "Created"}},
)
def upsert_keypoint(
    name: WsName, keypoint: KpName, body: KeypointIn, svc: Svc, response: Response
) -> WorkspaceOut:
    ws, created = svc.workspaces.upsert_keypoint(
        name, keypoint, body.position, body.wxyz, body.source
    )
    response.status_code = 201 if created else 200
    return WorkspaceOut.of(ws)


@router.delete(
    "/{name}/keypoints/{keypoint}",
    status_code=204,
    operation_id="delete_keypoint",
    dependencies=ADMIN,
    responses=errors(404, 422),
)
def delete_keypoint(name: WsName, keypoint: KpName, svc: Svc) -> Response:
    svc.workspaces.remove_keypoint(name, keypoint)
    return Response(status_code=204)
