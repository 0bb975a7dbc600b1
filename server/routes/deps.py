"""Dependencies shared by the routers: the services and the bearer-token check."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.auth import token_matches
from server.schemas import ErrorBody
from server.services import Services

bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer <token>`")


async def services(request: Request) -> Services:
    return request.app.state.services


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)] = None,
) -> None:
    # Async on purpose: a sync dependency would cost a thread hop on every request.
    expected = request.app.state.services.token
    given = None if credentials is None else f"Bearer {credentials.credentials}"
    if not token_matches(expected, given):
        raise HTTPException(
            status_code=401,
            detail="missing or invalid bearer token (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the error responses a route can give (all share ErrorBody)."""
    text = {
        401: "Missing or invalid bearer token",
        404: "Unknown name or id",
        409: "Conflict with what is stored or running",
        413: "Request body over the limit",
        422: "Invalid input (the field is named)",
    }
    return {
        c: {"model": ErrorBody, "description": text.get(c, "Error")} for c in (401, 413, *codes)
    }


AUTH = [Depends(require_token)]
