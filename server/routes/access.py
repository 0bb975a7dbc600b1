"""`/login`, `/logout`, `/me`, `/tokens` (each account's API tokens) and `/audit` (admin)."""

from __future__ import annotations

import math
from typing import Annotated

import anyio
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from server.accounts import MAX_PASSWORD_CHARS, Role, TokenInfo
from server.audit import AuditAction, AuditEntry
from server.auth import SESSION_COOKIE, Principal
from server.routes.deps import (
    ADMIN,
    AUTH,
    Who,
    client_address,
    cookie,
    errors,
    security_of,
)
from server.schemas import Name

router = APIRouter(tags=["access"])
TokenId = Annotated[int, Path(ge=1, le=2**62, description="Token id.")]


class LoginIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"name": "alice", "password": "correct horse"}]},
    )
    name: Name
    password: str = Field(min_length=1, max_length=MAX_PASSWORD_CHARS)


class MeOut(BaseModel):
    name: str
    role: Role
    via: str = Field(description="bootstrap (the API token), token or session.")
    expires_at: float | None = Field(None, description="Session expiry, UNIX time [s].")

    @classmethod
    def of(cls, p: Principal) -> MeOut:
        return cls(name=p.name, role=p.role, via=p.via, expires_at=p.expires_at)


class TokenIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"label": "frontend"}]}
    )
    label: str = Field("", max_length=100, pattern=r"^[ -~]*$", description="What it is for.")


class TokenOut(BaseModel):
    id: int
    account: str
    label: str
    created_at: float
    revoked_at: float | None

    @classmethod
    def of(cls, t: TokenInfo) -> TokenOut:
        return cls(
            id=t.id,
            account=t.account,
            label=t.label,
            created_at=t.created_at,
            revoked_at=t.revoked_at,
        )


class TokenCreated(TokenOut):
    token: str = Field(description="The token itself: shown only in this answer.")


class TokenList(BaseModel):
    tokens: list[TokenOut]


class AuditOut(BaseModel):
    id: int
    at: float = Field(description="UNIX time [s].")
    account: str
    role: str
    via: str
    client: str = Field(description="Client address (host:port).")
    action: str
    detail: str
    outcome: str = Field(description="ok, denied, or failed: why.")

    @classmethod
    def of(cls, e: AuditEntry) -> AuditOut:
        return cls(**vars(e))


class AuditPage(BaseModel):
    entries: list[AuditOut] = Field(description="Newest first.")
    total: int
    next_offset: int | None = Field(description="Offset of the next page; null at the end.")


@router.post("/login", operation_id="login", responses=errors(422, 429))
async def login(body: LoginIn, request: Request, response: Response) -> MeOut:
    """Open a session: sets the HttpOnly, SameSite=Strict session cookie (Secure under TLS)."""
    sec = security_of(request)
    client = request.client.host if request.client else "unknown"
    wait_s = sec.limiter.retry_after_s(client)
    if wait_s > 0:
        raise HTTPException(
            status_code=429,
            detail=f"login: too many failed attempts from {client}; retry in {wait_s:.0f} s",
            headers={"Retry-After": str(max(1, round(wait_s)))},
        )
    account = await anyio.to_thread.run_sync(sec.accounts.check_login, body.name, body.password)
    if account is None:
        sec.limiter.failed(client)
        raise HTTPException(status_code=401, detail="login: wrong name or password")
    sec.limiter.succeeded(client)
    ttl_s = sec.settings.session_ttl_s
    secret, expires_at = sec.accounts.open_session(account, ttl_s)
    response.set_cookie(
        SESSION_COOKIE,
        secret,
        max_age=math.ceil(ttl_s),
        path="/",
        httponly=True,
        samesite="strict",
        secure=request.url.scheme in ("https", "wss"),
    )
    who = Principal(account.name, account.role, "session", None, expires_at)
    sec.record(who, client_address(request), AuditAction.LOGIN)
    return MeOut.of(who)


@router.post("/logout", status_code=204, operation_id="logout", responses=errors())
async def logout(
    request: Request, who: Who, session: Annotated[str | None, Depends(cookie)] = None
) -> Response:
    """End this session (its cookie stops working at once, the UI's sockets close)."""
    sec = security_of(request)
    response = Response(status_code=204)
    if who.via == "session" and session:
        sec.accounts.close_session(session)
        sec.auth.forget(session)
        sec.record(who, client_address(request), AuditAction.LOGOUT)
        ended = getattr(request.app.state, "on_session_end", None)
        if ended is not None:
            await ended(who.secret_digest)
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return response


@router.get("/me", operation_id="get_me", dependencies=AUTH, responses=errors())
async def me(who: Who) -> MeOut:
    """Who this request acts as."""
    return MeOut.of(who)


@router.post("/tokens", status_code=201, operation_id="create_token", responses=errors(422))
def create_token(body: TokenIn, request: Request, who: Who, response: Response) -> TokenCreated:
    """A new API token acting as this account (`Authorization: Bearer <token>`)."""
    sec = security_of(request)
    info, secret = sec.accounts.create_token(who.name, body.label)
    sec.record(who, client_address(request), AuditAction.TOKEN_CREATE, f"id={info.id}")
    response.headers["Location"] = f"{request.url.path}/{info.id}"
    return TokenCreated(**TokenOut.of(info).model_dump(), token=secret)


def _scope(who: Principal) -> str | None:
    """Admins see and revoke every account's tokens; others only their own."""
    return None if who.allows(Role.ADMIN) else who.name


@router.get("/tokens", operation_id="list_tokens", responses=errors())
def list_tokens(request: Request, who: Who) -> TokenList:
    tokens = security_of(request).accounts.tokens(_scope(who))
    return TokenList(tokens=[TokenOut.of(t) for t in tokens])


@router.get("/tokens/{id}", operation_id="get_token", responses=errors(404, 422))
def get_token(id: TokenId, request: Request, who: Who) -> TokenOut:
    for t in security_of(request).accounts.tokens(_scope(who)):
        if t.id == id:
            return TokenOut.of(t)
    raise HTTPException(status_code=404, detail=f"token {id} does not exist")


@router.delete("/tokens/{id}", operation_id="revoke_token", responses=errors(404, 422))
def revoke_token(id: TokenId, request: Request, who: Who) -> TokenOut:
    """Revoke a token: it stops authenticating at once."""
    sec = security_of(request)
    info = sec.accounts.revoke_token(id, _scope(who))
    sec.auth.forget()
    sec.record(who, client_address(request), AuditAction.TOKEN_REVOKE, f"id={id}")
    return TokenOut.of(info)


@router.get("/audit", operation_id="list_audit", dependencies=ADMIN, responses=errors(422))
def list_audit(
    request: Request,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> AuditPage:
    """The audit trail, newest first, `limit` entries from `offset`."""
    entries, total = security_of(request).audit.page(offset, limit)
    end = offset + len(entries)
    return AuditPage(
        entries=[AuditOut.of(e) for e in entries],
        total=total,
        next_offset=end if end < total else None,
    )
