"""`/recordings`: start and stop episodes, keep or discard them, download their MCAP file."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from server.errors import ConflictError
from server.recording import Recording, RecordingService
from server.routes.deps import AUTH, OPERATOR, errors, services
from server.schemas import Name
from server.services import Services

router = APIRouter(prefix="/recordings", tags=["recordings"], dependencies=AUTH)
Svc = Annotated[Services, Depends(services)]
Id = Annotated[int, Path(ge=1, le=2**63 - 1, description="Recording id.")]


class StartIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    name: Name = Field(description="Episode name (letters, digits, `_.-`, at most 64).")
    task: str = Field("", max_length=1000, description="What the operator demonstrates.")
    robots: list[Name] | None = Field(
        None,
        min_length=1,
        json_schema_extra={"uniqueItems": True},
        description="Arms of the cell to record, each once (default: all).",
    )


class RecordingOut(BaseModel):
    id: int
    name: str
    task: str
    robots: list[str]
    status: str = Field(description="recording | stopped | kept | discarded")
    interrupted: bool = Field(description="The server stopped without stopping it.")
    rate_hz: float
    frames: int = Field(description="Loop ticks recorded.")
    dropped: int = Field(description="Ticks lost (queue full or gaps).")
    bytes: int
    duration_s: float
    error: str | None
    started_at: float
    stopped_at: float | None

    @classmethod
    def of(cls, r: Recording) -> RecordingOut:
        return cls(
            id=r.id,
            name=r.name,
            task=r.task,
            robots=list(r.robots),
            status=r.status.value,
            interrupted=r.interrupted,
            rate_hz=r.rate_hz,
            frames=r.frames,
            dropped=r.dropped,
            bytes=r.bytes,
            duration_s=r.duration_s,
            error=r.error,
            started_at=r.started_at,
            stopped_at=r.stopped_at,
        )


class RecordingList(BaseModel):
    recordings: list[RecordingOut]


def _service(svc: Services) -> RecordingService:
    rec = getattr(svc, "recordings", None)
    if rec is None:
        raise ConflictError("recording is not available in this server", code="no_recorder")
    return rec


@router.post(
    "",
    operation_id="start_recording",
    dependencies=OPERATOR,
    status_code=201,
    responses=errors(404, 409, 422),
)
def start(body: StartIn, svc: Svc, response: Response) -> RecordingOut:
    """Start an episode: every tick of the loop, for the named arms, into one MCAP file."""
    rec = _service(svc).start(body.name, body.task, body.robots)
    response.headers["Location"] = f"/api/v1/recordings/{rec.id}"
    return RecordingOut.of(rec)


@router.get("", operation_id="list_recordings", responses=errors())
def list_recordings(svc: Svc) -> RecordingList:
    return RecordingList(recordings=[RecordingOut.of(r) for r in _service(svc).list()])


@router.get("/{rec_id}", operation_id="get_recording", responses=errors(404))
def get(rec_id: Id, svc: Svc) -> RecordingOut:
    return RecordingOut.of(_service(svc).get(rec_id))


@router.post(
    "/{rec_id}/stop",
    operation_id="stop_recording",
    dependencies=OPERATOR,
    responses=errors(404, 409),
)
def stop(rec_id: Id, svc: Svc) -> RecordingOut:
    return RecordingOut.of(_service(svc).stop(rec_id))


@router.post(
    "/{rec_id}/keep",
    operation_id="keep_recording",
    dependencies=OPERATOR,
    responses=errors(404, 409),
)
def keep(rec_id: Id, svc: Svc) -> RecordingOut:
    return RecordingOut.of(_service(svc).keep(rec_id))


@router.post(
    "/{rec_id}/discard",
    operation_id="discard_recording",
    dependencies=OPERATOR,
    responses=errors(404),
)
def discard(rec_id: Id, svc: Svc) -> RecordingOut:
    """Throw the take away (stops it if it runs); its file is deleted."""
    return RecordingOut.of(_service(svc).discard(rec_id))


@router.delete(
    "/{rec_id}",
    operation_id="delete_recording",
    dependencies=OPERATOR,
    status_code=204,
    responses=errors(404),
)
def delete(rec_id: Id, svc: Svc) -> Response:
    _service(svc).delete(rec_id)
    return Response(status_code=204)


@router.get(
    "/{rec_id}/mcap",
    operation_id="get_recording_mcap",
    responses={**errors(404, 409), 200: {"content": {"application/octet-stream": {}}}},
    response_class=FileResponse,
)
def mcap(rec_id: Id, svc: Svc) -> FileResponse:
    """The episode's MCAP file (open it in Foxglove)."""
    path = _service(svc).mcap_path(rec_id)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)
