"""`/maps`: fit (in a worker thread), list, get, refit, delete, evaluate."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated, Any

import anyio
import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from server.audit import AuditAction
from server.errors import ConflictError, InvalidInputError
from server.routes.deps import AUTH, command, errors, services
from server.schemas import EvaluateBatch, EvaluateOne, MapIn, MapList, MapOut, PoseBatchOut, PoseOut
from server.services import Services
from server.validation import check_wxyz

router = APIRouter(prefix="/maps", tags=["maps"], dependencies=AUTH)
MapId = Annotated[int, Path(ge=1, le=2**62, description="Map id.")]
Svc = Annotated[Services, Depends(services)]
# Batches up to this size are mapped on the event loop (tens of microseconds); larger ones
# in a worker thread so one big batch never stalls other requests.
INLINE_POSES = 64


def _fit_limiter(request: Request) -> anyio.CapacityLimiter:
    state = request.app.state
    limiter = getattr(state, "fit_limiter", None)
    if limiter is None:
        limiter = anyio.CapacityLimiter(state.services.settings.fit_workers)
        state.fit_limiter = limiter
    return limiter


@router.post(
    "",
    status_code=201,
    operation_id="create_map",
    responses=errors(404, 409, 422),
    dependencies=command(AuditAction.FIT_MAP),
)
async def create_map(body: MapIn, request: Request, svc: Svc) -> MapOut:
    """Fit a map from `primary`'s keypoints to `follower`'s (matched by name) and store it."""
    with _state_conflicts():
        record = await anyio.to_thread.run_sync(
            lambda: svc.maps.create(body.primary, body.follower, body.method, body.options),
            limiter=_fit_limiter(request),
        )
    return MapOut.of(record)


@contextmanager
def _state_conflicts() -> Iterator[None]:
    """Too few keypoints in a workspace is the stored workspace's state, not the request's
    shape (as too_few_shared_keypoints): 409, same code, message and field."""
    try:
        yield
    except InvalidInputError as exc:
        if exc.code != "too_few_keypoints":
            raise
        raise ConflictError(str(exc), field=exc.field, code=exc.code) from None


@router.get("", operation_id="list_maps", responses=errors(422))
def list_maps(
    svc: Svc,
    primary: Annotated[str | None, Query(max_length=64)] = None,
    follower: Annotated[str | None, Query(max_length=64)] = None,
) -> MapList:
    return MapList(maps=[MapOut.of(r) for r in svc.maps.list(primary, follower)])


@router.get("/{id}", operation_id="get_map", responses=errors(404, 422))
def get_map(id: MapId, svc: Svc) -> MapOut:
    return MapOut.of(svc.maps.get(id))


@router.delete(
    "/{id}",
    status_code=204,
    operation_id="delete_map",
    responses=errors(404, 409, 422),
    dependencies=command(AuditAction.DELETE_MAP),
)
def delete_map(id: MapId, svc: Svc) -> Response:
    svc.maps.delete(id)
    return Response(status_code=204)


@router.post(
    "/{id}/refit",
    operation_id="refit_map",
    responses=errors(404, 409, 422),
    dependencies=command(AuditAction.REFIT),
)
async def refit_map(id: MapId, request: Request, svc: Svc) -> MapOut:
    """Fit again from the workspaces' current keypoints (clears `stale`)."""
    with _state_conflicts():
        record = await anyio.to_thread.run_sync(
            lambda: svc.maps.refit(id), limiter=_fit_limiter(request)
        )
    return MapOut.of(record)


EVALUATE_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "anyOf": [
                        {"$ref": "#/components/schemas/EvaluateOne"},
                        {"$ref": "#/components/schemas/EvaluateBatch"},
                    ]
                }
            }
        },
    }
}


@router.post(
    "/{id}/evaluate",
    operation_id="evaluate_map",
    response_model=PoseOut | PoseBatchOut,
    responses=errors(404, 422),
    openapi_extra=EVALUATE_OPENAPI,
)
async def evaluate_map(id: MapId, request: Request, svc: Svc) -> Any:
    """Map one pose `{position, wxyz?, velocity?}` or a batch `{"poses": [...]}` (<= 10 000)."""
    # The hot path of the API: the body is validated by pydantic-core straight from the
    # bytes (the same models as documented), skipping FastAPI's generic body machinery.
    raw = await request.body()
    # Pick the branch by the one key that tells them apart: validating against the union
    # would parse a 10 000-pose batch twice.
    model = EvaluateBatch if b'"poses"' in raw else EvaluateOne
    try:
        body = model.model_validate_json(raw or b"null")
    except ValidationError as exc:
        raise RequestValidationError(
            [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors()]
        ) from None
    batch = isinstance(body, EvaluateBatch)
    poses = body.poses if batch else [body]
    positions, wxyz, velocities = _arrays(poses, batch)
    fitted = svc.maps.cached_map(id)
    if fitted is None:
        fitted = await anyio.to_thread.run_sync(svc.maps.get_map, id)

    def run() -> Any:
        return svc.maps.evaluate(id, positions, wxyz, velocities, body.jacobian, fitted=fitted)

    result = run() if len(poses) <= INLINE_POSES else await anyio.to_thread.run_sync(run)
    out = _poses_json(result, len(poses))
    # A JSONResponse skips FastAPI's response re-validation: the shapes are ours already.
    return JSONResponse({"poses": out} if batch else out[0])


def _arrays(
    poses: list[Any], batch: bool
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    positions = np.array([p.position for p in poses], dtype=float)
    has_q = [p.wxyz is not None for p in poses]
    if any(has_q) and not all(has_q):
        from server.errors import InvalidInputError

        raise InvalidInputError(
            "poses: give wxyz for every pose of a batch or for none", field="poses"
        )
    wxyz = None
    if has_q[0]:
        wxyz = np.array(
            [
                check_wxyz(p.wxyz, f"poses.{i}.wxyz" if batch else "wxyz")
                for i, p in enumerate(poses)
            ],
            dtype=float,
        )
    has_v = [p.velocity is not None for p in poses]
    if any(has_v) and not all(has_v):
        from server.errors import InvalidInputError

        raise InvalidInputError(
            "poses: give velocity for every pose of a batch or for none", field="poses"
        )
    velocities = np.array([p.velocity for p in poses], dtype=float) if has_v[0] else None
    return positions, wxyz, velocities


def _poses_json(result: Any, n: int) -> list[dict[str, Any]]:
    pos = result.position.tolist()
    quat = None if result.wxyz is None else result.wxyz.tolist()
    vel = None if result.velocity is None else result.velocity.tolist()
    jac = None if result.jacobian is None else result.jacobian.tolist()
    out = []
    for i in range(n):
        item: dict[str, Any] = {"position": pos[i], "wxyz": None if quat is None else quat[i]}
        if vel is not None:
            item["velocity"] = vel[i]
        if jac is not None:
            item["jacobian"] = jac[i]
        out.append(item)
    return out
