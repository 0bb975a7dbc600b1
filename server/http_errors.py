"""Every 4xx (and the rare 5xx) as `{"error": {"code", "message", "field"}}`."""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mapping.errors import MappingError, ReplicaError
from server.errors import ServerError

log = logging.getLogger(__name__)

_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "too_many_requests",
}


def error_response(
    status: int,
    code: str,
    message: str,
    field: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    return JSONResponse(
        error_body(code, message, field, **extra), status_code=status, headers=headers
    )


def error_body(code: str, message: str, field: str | None = None, **extra: Any) -> dict[str, Any]:
    """The body of every error answer."""
    return {"error": {"code": code, "message": message, "field": field, **extra}}


def unexpected_body(exc: Exception) -> dict[str, Any]:
    """A 500's body: the exception's type only (the traceback goes to the log)."""
    return error_body("internal", f"internal error: {type(exc).__name__}")


def _loc_field(loc: tuple[Any, ...]) -> str | None:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    # Union bodies add the model name to the location; drop it for a clean path.
    parts = [p for p in parts if not _is_model(p)]
    return ".".join(parts) or None


def _allowed_methods(app: Any, path: str) -> list[str]:
    table = getattr(app.state, "allowed_methods", None)
    if table is None:
        table = []
        for template, ops in app.openapi().get("paths", {}).items():
            pattern = re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template))
            table.append((re.compile(f"^{pattern}$"), sorted(m.upper() for m in ops)))
        app.state.allowed_methods = table
    for regex, methods in table:
        if regex.match(path):
            return methods
    return []


def _is_model(part: Any) -> bool:
    # Model names are CamelCase; fields such as `K` or `T_workspace_camera` are not models.
    return (
        isinstance(part, str)
        and part[:1].isupper()
        and part.isidentifier()
        and len(part) > 1
        and "_" not in part
    )


def _best_branch(errors: list[Any]) -> list[Any]:
    """For a union body, the errors of the branch the client most likely meant: the one with
    the fewest missing or unexpected top-level fields."""
    groups: dict[str, list[Any]] = {}
    for e in errors:
        loc = tuple(e.get("loc", ()))
        key = loc[1] if len(loc) > 1 and _is_model(loc[1]) else ""
        groups.setdefault(key, []).append(e)
    if len(groups) < 2:
        return errors

    def misfit(group: list[Any]) -> int:
        return sum(
            1
            for e in group
            if e.get("type") in ("missing", "extra_forbidden") and len(e.get("loc", ())) <= 3
        )

    return min(groups.values(), key=misfit)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServerError)
    async def _server_error(request: Request, exc: ServerError) -> JSONResponse:
        return error_response(exc.status, exc.code, exc.message, exc.field)

    @app.exception_handler(MappingError)
    async def _mapping_error(request: Request, exc: MappingError) -> JSONResponse:
        return error_response(422, "validation_error", str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        if not errors:
            return error_response(422, "validation_error", "invalid request")
        errors = _best_branch(errors)
        first = errors[0]
        bad_json = next((e for e in errors if e.get("type") == "json_invalid"), None)
        if bad_json is not None:  # its location is a character offset, not a field
            why = (bad_json.get("ctx") or {}).get("error", "")
            message = f"body: not valid JSON ({why}, at character {bad_json['loc'][-1]})"
            return error_response(422, "validation_error", message, "body")
        field = _loc_field(tuple(first.get("loc", ())))
        msg = str(first.get("msg", "invalid value"))
        details = [
            {"field": _loc_field(tuple(e.get("loc", ()))), "message": str(e.get("msg", ""))}
            for e in errors[:20]
        ]
        message = f"{field}: {msg}" if field else msg
        return error_response(422, "validation_error", message, field, details=details)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400:
            # FastAPI's "error parsing the body" (e.g. invalid UTF-8): the same class as
            # malformed JSON, so the same answer.
            return error_response(
                422, "validation_error", f"body: cannot be parsed ({exc.detail})", "body"
            )
        code = _CODES.get(exc.status_code, "error")
        message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # Starlette lists only the methods of the one route it matched; a path often has
            # several routes (one per method), so answer with all of them.
            allowed = _allowed_methods(request.app, request.url.path)
            if allowed:
                headers["Allow"] = ", ".join(allowed)
                message = f"method {request.method} not allowed here; use {', '.join(allowed)}"
        return error_response(exc.status_code, code, message, headers=headers or None)

    @app.exception_handler(ReplicaError)
    async def _replica_error(request: Request, exc: ReplicaError) -> JSONResponse:
        return error_response(409, "conflict", str(exc))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse(unexpected_body(exc), status_code=500)
