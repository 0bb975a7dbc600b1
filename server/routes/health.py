"""`/healthz` (the process answers) and `/readyz` (store open; loop running when configured)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from server.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="healthz")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    operation_id="readyz",
    responses={503: {"model": Ready, "description": "Not ready"}},
)
def readyz(request: Request) -> JSONResponse:
    svc = request.app.state.services
    store_ok = svc.store.ping()
    loop_ok = None
    if svc.settings.loop:
        loop = svc.runtime.loop
        loop_ok = loop is not None and _running(loop)
    ready = store_ok and loop_ok is not False
    body = Ready(
        ready=ready,
        store=store_ok,
        loop=loop_ok,
        schema_version=svc.store.schema_version if store_ok else None,
    )
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


def _running(loop: object) -> bool:
    running = getattr(loop, "running", None)
    if running is not None:
        return bool(running() if callable(running) else running)
    return True
