"""`WS /api/v1/stream`: the teleop state (follower targets, joint states, safety) pushed at
`settings.stream_rate_hz` (>= 30 Hz). Auth: `Authorization: Bearer <token>` header,
`?token=<token>` for browsers, which cannot set WebSocket headers, or the session cookie
(from a page of this server)."""

from __future__ import annotations

import json
import time

import anyio
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.routes.deps import ws_principal
from server.schemas import state_json

router = APIRouter(tags=["stream"])


@router.websocket("/stream")
async def stream(ws: WebSocket) -> None:
    svc = ws.app.state.services
    if ws_principal(ws) is None:
        await ws.close(code=1008, reason="missing or invalid bearer token or session")
        return
    await ws.accept()
    period_s = 1.0 / svc.settings.stream_rate_hz
    next_s = time.monotonic()
    try:
        while True:
            if svc.teleop.loop is not None:  # a snapshot copy: cheap, no database
                state = svc.teleop.state()
            else:
                state = await anyio.to_thread.run_sync(svc.teleop.state)
            await ws.send_text(json.dumps({"type": "state", **state_json(state)}))
            next_s += period_s
            delay = next_s - time.monotonic()
            if delay < -period_s:  # fell behind (slow client): skip, do not burst
                next_s = time.monotonic()
                delay = 0.0
            await anyio.sleep(max(0.0, delay))
    except (WebSocketDisconnect, RuntimeError):
        return
