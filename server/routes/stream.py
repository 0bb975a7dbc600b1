"""`WS /api/v1/stream`: the teleop state (follower targets, joint states, safety) pushed at
`settings.stream_rate_hz` (>= 30 Hz), and a streaming input for frontends: the same socket
accepts

    {"type": "target", "position": [x, y, z], "wxyz": [w, x, y, z], "seq": 17, "stamp_s": t}
    {"type": "gripper", "robot": "left_arm", "closure": 0.5}
    {"type": "clutch", "engaged": true}

(`seq`, `stamp_s` optional: the sender's counter and `time.time()`), so a frontend needs no
HTTP round trip per target. A refused message is answered with `{"type": "error", "for":
<type>, "seq": ..., "field": ..., "code": ..., "message": ...}`; accepted ones only show in the
state stream. Auth: `Authorization: Bearer <token>` header, `?token=<token>` for browsers,
which cannot set WebSocket headers, or the session cookie (from a page of this server)."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Any

import anyio
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.accounts import Role
from server.audit import AuditAction
from server.auth import Principal
from server.errors import ForbiddenError, InvalidInputError, ServerError
from server.routes.deps import (
    client_address,
    forbidden_message,
    note_target_source,
    security_of,
    ws_principal,
)
from server.schemas import state_message
from server.security import Security

router = APIRouter(tags=["stream"])


@router.websocket("/stream")
async def stream(ws: WebSocket) -> None:
    svc = ws.app.state.services
    who = ws_principal(ws)
    if who is None:
        await ws.close(code=1008, reason="missing or invalid bearer token or session")
        return
    await ws.accept()
    sender = _Sender(who, security_of(ws), client_address(ws))
    try:
        async with anyio.create_task_group() as tg:
            tg.start_soon(_receive, ws, svc, sender, tg.cancel_scope)
            await _send_states(ws, svc)
    except (WebSocketDisconnect, RuntimeError):
        return


async def _send_states(ws: WebSocket, svc: Any) -> None:
    period_s = 1.0 / svc.settings.stream_rate_hz
    next_s = time.monotonic()
    while True:
        if svc.teleop.loop is not None:  # a snapshot copy: cheap, no database
            state = svc.teleop.state()
        else:
            state = await anyio.to_thread.run_sync(svc.teleop.state)
        await ws.send_text(state_message(state))
        next_s += period_s
        delay = next_s - time.monotonic()
        if delay < -period_s:  # fell behind (slow client): skip, do not burst
            next_s = time.monotonic()
            delay = 0.0
        await anyio.sleep(max(0.0, delay))


@dataclass(frozen=True)
class _Sender:
    """Who sends on a socket (its commands need the operator's role and are audited as the
    REST routes' are)."""

    who: Principal
    security: Security
    client: str

    def check(self, action: AuditAction) -> None:
        if not self.who.allows(Role.OPERATOR):
            self.security.record(self.who, self.client, action, "ws", outcome="denied")
            raise ForbiddenError(forbidden_message(self.who, Role.OPERATOR))

    async def audited(self, action: AuditAction, detail: str, call: Any, *args: Any) -> None:
        self.check(action)
        try:
            await anyio.to_thread.run_sync(call, *args)
        except Exception as exc:
            self.security.record(self.who, self.client, action, detail, outcome=f"failed: {exc}")
            raise
        self.security.record(self.who, self.client, action, detail)


async def _receive(ws: WebSocket, svc: Any, sender: _Sender, scope: Any) -> None:
    try:
        while True:
            text = await ws.receive_text()
            reply = await _handle(svc, sender, text)
            if reply is not None:
                await ws.send_text(json.dumps(reply))
    except (WebSocketDisconnect, RuntimeError):
        scope.cancel()


async def _handle(svc: Any, sender: _Sender, text: str) -> dict[str, Any] | None:
    kind, seq = None, None
    try:
        try:
            msg = json.loads(text)
        except ValueError:
            raise InvalidInputError("message: not JSON", field="message") from None
        if not isinstance(msg, dict):
            raise InvalidInputError("message: must be a JSON object", field="message")
        kind, seq = msg.get("type"), msg.get("seq")
        teleop = svc.teleop
        if kind == "target":
            sender.check(AuditAction.TARGET_SOURCE)
            seq = _optional_int(msg.get("seq"), "seq")
            stamp = _optional_float(msg.get("stamp_s"), "stamp_s")
            if "position" not in msg:
                raise InvalidInputError("position: required", field="position")
            note_target_source(sender.security, sender.who, sender.client, "ws")
            # Publishing is microseconds: inline, no thread hop.
            teleop.set_primary_target(msg["position"], msg.get("wxyz"), seq=seq, stamp_s=stamp)
        elif kind == "gripper":
            robot, closure = msg.get("robot"), msg.get("closure")
            if not isinstance(robot, str):
                raise InvalidInputError("robot: required, a robot name", field="robot")
            detail = f"ws robot={robot} closure={closure}"
            await sender.audited(AuditAction.GRIPPER, detail, teleop.set_gripper, robot, closure)
        elif kind == "clutch":
            engaged = msg.get("engaged")
            if not isinstance(engaged, bool):
                raise InvalidInputError("engaged: required, true or false", field="engaged")
            action = AuditAction.ENGAGE if engaged else AuditAction.DISENGAGE
            await sender.audited(action, "ws", teleop.engage if engaged else teleop.disengage)
        else:
            raise InvalidInputError(
                f"type: {kind!r} is not one of target, gripper, clutch", field="type"
            )
    except ServerError as exc:
        return {
            "type": "error",
            "for": kind,
            "seq": seq,
            "field": getattr(exc, "field", None),
            "code": getattr(exc, "code", None),
            "message": str(exc),
        }
    return None


def _optional_int(value: Any, name: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InvalidInputError(f"{name}: must be an integer >= 0", field=name)
    return value


def _optional_float(value: Any, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidInputError(f"{name}: must be a finite number", field=name)
    return float(value)
