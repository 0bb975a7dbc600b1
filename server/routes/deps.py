"""Dependencies shared by the routers: the services, who the request is (bearer token or
session cookie), the role a route needs, and the audit of commands.

Each router depends on `AUTH` (any account: an observer sees everything); a route that needs
more names it once in its decorator: `dependencies=OPERATOR`, `ADMIN`, or
`command(AuditAction.ENGAGE)` for a command that is audited too.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated, Any
from urllib.parse import urlsplit

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer

from server.accounts import Role
from server.audit import AuditAction
from server.auth import SESSION_COOKIE, Principal
from server.schemas import ErrorBody
from server.security import Security
from server.services import Services

bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer <token>`")
cookie = APIKeyCookie(
    name=SESSION_COOKIE, auto_error=False, description="Session cookie set by `POST /login`."
)
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
UNAUTHORIZED = "missing or invalid bearer token (Authorization: Bearer <token>) or session"


async def services(request: Request) -> Services:
    return request.app.state.services


def security_of(request: Any) -> Security:
    return request.app.state.security


def client_address(request: Any) -> str:
    client = request.client
    return "unknown" if client is None else f"{client.host}:{client.port}"


def origin_allowed(request: Any) -> bool:
    """A cookie-authenticated write must come from a page of this server (or a configured
    CORS origin): the Origin header's host must be the Host the request was sent to."""
    origin = request.headers.get("origin")
    if not origin:
        return False
    settings = security_of(request).settings
    if origin in settings.cors_origins:
        return True
    return urlsplit(origin).netloc == request.headers.get("host", "")


def principal_of(request: Any, token: str | None, session: str | None) -> Principal | None:
    sec = security_of(request)
    if token:
        return sec.auth.bearer(token)
    return sec.auth.session(session)


def bearer_token(header: str | None) -> str | None:
    """The token of an `Authorization: Bearer <token>` header (scheme case-insensitive, one or
    more spaces); None for no header, another scheme or no token."""
    scheme, _, token = (header or "").partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


def ws_principal(ws: Any) -> Principal | None:
    """Who a WebSocket is: `Authorization: Bearer`, `?token=` (browsers cannot set headers on
    a WebSocket) or the session cookie, which counts only from a page of this server."""
    token = bearer_token(ws.headers.get("authorization")) or ws.query_params.get("token")
    if token:
        return security_of(ws).auth.bearer(token)
    session = ws.cookies.get(SESSION_COOKIE)
    if session and origin_allowed(ws):
        return security_of(ws).auth.session(session)
    return None


async def authenticate(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)] = None,
    session: Annotated[str | None, Depends(cookie)] = None,
) -> Principal:
    # Async on purpose: a sync dependency would cost a thread hop on every request.
    token = None if credentials is None else credentials.credentials
    principal = principal_of(request, token, session)
    if principal is None:
        raise HTTPException(
            status_code=401, detail=UNAUTHORIZED, headers={"WWW-Authenticate": "Bearer"}
        )
    if (
        principal.via == "session"
        and request.method not in SAFE_METHODS
        and not origin_allowed(request)
    ):
        raise HTTPException(
            status_code=403, detail="origin: a session's writes must come from this server"
        )
    request.state.principal = principal
    return principal


Who = Annotated[Principal, Depends(authenticate)]


def forbidden_message(who: Principal, needed: Role) -> str:
    return f"role: '{who.name}' is {who.role.value}; this needs {needed.value}"


def _forbidden(who: Principal, needed: Role) -> HTTPException:
    return HTTPException(status_code=403, detail=forbidden_message(who, needed))


def require(needed: Role) -> Any:
    async def check(who: Who) -> Principal:
        if not who.allows(needed):
            raise _forbidden(who, needed)
        return who

    check.__name__ = f"require_{needed.value}"
    return check


def note_target_source(sec: Security, who: Principal, client: str, channel: str) -> None:
    """Audit a change of who sends the primary target (account, channel, client); the
    targets themselves are not audited, only the change of their source."""
    before = sec.target_source_changed(who, client, channel)
    if before is not None:
        sec.record(
            who, client, AuditAction.TARGET_SOURCE, f"{channel} (before: {before or 'none'})"
        )


def command(action: AuditAction, needed: Role = Role.OPERATOR) -> list[Any]:
    """The dependency of a route that moves, stops or changes what drives a robot: the role
    check, and an audit entry with the outcome (refusals included)."""

    async def audited(request: Request, who: Who) -> AsyncIterator[None]:
        sec = security_of(request)
        client = client_address(request)
        detail = " ".join(f"{k}={v}" for k, v in request.path_params.items())
        if action is AuditAction.ASSIGN_MAP:
            body = (await request.body())[:200].decode(errors="replace")
            detail = f"{detail} {body}".strip()
        if not who.allows(needed):
            sec.record(who, client, action, detail, outcome="denied")
            raise _forbidden(who, needed)
        if action is AuditAction.TARGET_SOURCE:
            note_target_source(sec, who, client, "rest")
            yield
            return
        try:
            yield
        except Exception as exc:
            sec.record(who, client, action, detail, outcome=f"failed: {exc}")
            raise
        sec.record(who, client, action, detail)

    audited.__name__ = f"audit_{action.value}"
    return [Depends(audited)]


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the error responses a route can give (all share ErrorBody)."""
    text = {
        401: "Missing or invalid bearer token or session",
        403: "The account's role does not allow this",
        404: "Unknown name or id",
        409: "Conflict with what is stored or running",
        413: "Request body over the limit",
        422: "Invalid input (the field is named)",
        429: "Too many failed logins from this client",
    }
    return {
        c: {"model": ErrorBody, "description": text.get(c, "Error")}
        for c in (401, 403, 413, *codes)
    }


AUTH = [Depends(authenticate)]
OPERATOR = [Depends(require(Role.OPERATOR))]
ADMIN = [Depends(require(Role.ADMIN))]
