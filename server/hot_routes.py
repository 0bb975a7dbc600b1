"""The two routes a robot's safety and a frontend's control rate depend on, answered without
FastAPI's machinery: `PUT /api/v1/teleop/primary-target` (sent at the control rate) and
`POST /api/v1/teleop/estop` (an emergency).

FastAPI's routing (some thirty route matches), dependency solving and response validation cost
these requests about a millisecond of the event loop's time on this machine, which is more
than everything they do. This pure ASGI layer answers them with the same parts the routes use:
the same authentication (`principal_of`, the origin check of a cookie's writes), the same role
and audit (`note_target_source`, the audit record of an e-stop), the same request model
(`TargetIn`), the same service call and the same response model (`TeleopStateOut`).

It answers only what it is sure of. A request it cannot authenticate, whose role falls short,
whose body the model refuses, or for a loop inside this process (which may wait for a gap
between ticks, off the event loop) goes on to the app unchanged, body included, so every
refusal is the app's own answer (its status, message, audit entry). What the service refuses
(a target outside the box, a latched e-stop) is answered here with the app's error body.
The routes stay declared in the app: they document the API (OpenAPI) and answer the rest.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from typing import Any

import orjson
from pydantic import ValidationError
from starlette.requests import Request

from server.accounts import Role
from server.audit import AuditAction
from server.auth import SESSION_COOKIE
from server.errors import ServerError
from server.http_errors import error_body, unexpected_body
from server.routes.deps import (
    SAFE_METHODS,
    bearer_token,
    client_address,
    note_target_source,
    origin_allowed,
    principal_of,
    security_of,
)
from server.schemas import TargetIn, TeleopStateOut

log = logging.getLogger(__name__)

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]

_JSON = [(b"content-type", b"application/json")]


class HotRoutes:
    """ASGI middleware: answers the target PUT and the e-stop POST under `prefix`; counts
    them in `answered` (what it passed on to the app is in `passed`)."""

    def __init__(self, app: Any, prefix: str) -> None:
        self.app = app
        self.target_path = f"{prefix}/teleop/primary-target"
        self.estop_path = f"{prefix}/teleop/estop"
        self.answered = 0
        self.passed = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            path, method = scope["path"], scope["method"]
            if method == "PUT" and path == self.target_path:
                await self._serve(scope, receive, send, self._target, Role.OPERATOR)
                return
            if method == "POST" and path == self.estop_path:
                await self._serve(scope, receive, send, self._estop, Role.OBSERVER)
                return
        await self.app(scope, receive, send)

    async def _serve(
        self,
        scope: Scope,
        receive: Receive,
        send: Send,
        handler: Callable[[Request, Any, bytes], tuple[int, bytes] | None],
        needed: Role,
    ) -> None:
        body, rest = await _read_body(receive)
        request = Request(scope)
        answer = None
        svc = scope["app"].state.services
        who = _principal(request)
        if (
            who is not None
            and who.allows(needed)
            and getattr(svc.teleop.loop, "answers_after_effect", False)
        ):
            request.state.principal = who
            answer = handler(request, who, body)
        if answer is None:
            self.passed += 1
            await self.app(scope, _replay(body, rest, receive), send)
            return
        self.answered += 1
        status, content = answer
        headers = [*_JSON, (b"content-length", str(len(content)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": content})

    def _target(self, request: Request, who: Any, body: bytes) -> tuple[int, bytes] | None:
        if not _is_json(request.headers.get("content-type", "")):
            return None  # the app reads such a body as no JSON at all (its 422)
        try:
            target = TargetIn.model_validate_json(body)
        except ValidationError:
            return None  # the app names the field
        note_target_source(security_of(request), who, client_address(request), "rest")
        teleop = request.app.state.services.teleop

        def put() -> Any:
            teleop.set_primary_target(target.position, target.wxyz)
            return teleop.state()

        status, content, _ = _answer(put)
        return status, content

    def _estop(self, request: Request, who: Any, body: bytes) -> tuple[int, bytes] | None:
        status, content, failure = _answer(request.app.state.services.teleop.estop)
        outcome = "ok" if failure is None else f"failed: {failure}"
        security_of(request).record(
            who, client_address(request), AuditAction.ESTOP, "", outcome=outcome
        )
        return status, content


def _answer(call: Callable[[], Any]) -> tuple[int, bytes, str | None]:
    """Run the service call: status, body (the state it returns, or the app's error body) and
    what failed (None when nothing did)."""
    try:
        return 200, TeleopStateOut.of(call()).model_dump_json().encode(), None
    except ServerError as exc:
        return exc.status, orjson.dumps(error_body(exc.code, exc.message, exc.field)), str(exc)
    except Exception as exc:  # as the app's last handler: logged, never a traceback out
        log.exception("unexpected error on a hot route")
        return 500, orjson.dumps(unexpected_body(exc)), str(exc)


def _is_json(content_type: str) -> bool:
    """As FastAPI decides whether to parse a body as JSON: application/json or
    application/*+json, parameters ignored."""
    kind = content_type.split(";", 1)[0].strip().lower()
    return kind == "application/json" or (
        kind.startswith("application/") and kind.endswith("+json")
    )


def _principal(request: Request) -> Any:
    """As `deps.authenticate`, or None where the app must answer (401/403)."""
    header = request.headers.get("authorization")
    token = bearer_token(header)
    if header is not None and token is None:
        return None  # the app's answer: HTTPBearer leaves it to the cookie or refuses it
    session = None if token else request.cookies.get(SESSION_COOKIE)
    who = principal_of(request, token, session)
    if who is None:
        return None
    if who.via == "session" and request.method not in SAFE_METHODS and not origin_allowed(request):
        return None
    return who


async def _read_body(receive: Receive) -> tuple[bytes, list[Message]]:
    """The whole request body, and any message after it (a disconnect) to hand on."""
    chunks: list[bytes] = []
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return b"".join(chunks), [message]
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks), []


def _replay(body: bytes, rest: list[Message], receive: Receive) -> Receive:
    pending = [{"type": "http.request", "body": body, "more_body": False}, *rest]

    async def replayed() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replayed


__all__ = ["HotRoutes"]
