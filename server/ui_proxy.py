"""The operator UI behind a login, on the REST port: `/ui/login`, `/ui/logout` and `/ui/`,
a reverse proxy to the Viser server, which listens on loopback only.

Every HTTP request and WebSocket under `/ui/` needs a valid session cookie (a WebSocket also
this server's Origin); without one a page request is sent to the login page, anything else
is refused. The proxy hands Viser, with each WebSocket, a one-time ticket naming the session's
account, so the UI knows who each tab is (`web.access`): an observer's tab gets no driving
controls, and its commands are refused and audited like the REST API's.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from server.accounts import Role
from server.audit import AuditAction
from server.auth import SESSION_COOKIE, Principal
from server.routes.deps import origin_allowed, security_of

log = logging.getLogger(__name__)
router = APIRouter(include_in_schema=False)
TICKET_HEADER = "x-replica-ticket"
# A ticket is used within moments of being made (the proxy opens Viser's socket at once).
TICKET_TTL_S = 30.0
_FORWARD_HEADERS = ("content-type", "cache-control", "etag", "last-modified")


@dataclass
class _Tab:
    who: Principal
    client: str
    made_s: float
    socket: WebSocket | None = None


@dataclass
class TabRegistry:
    """Tickets -> who opened the tab; the open proxied sockets per session (to close them
    when the session ends)."""

    _tabs: dict[str, _Tab] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def issue(self, who: Principal, client: str) -> str:
        ticket = secrets.token_urlsafe(32)
        now = time.monotonic()
        with self._lock:
            for key in [k for k, t in self._tabs.items() if t.socket is None]:
                if now - self._tabs[key].made_s > TICKET_TTL_S:
                    del self._tabs[key]
            self._tabs[ticket] = _Tab(who, client, now)
        return ticket

    def opened(self, ticket: str, socket: WebSocket) -> None:
        with self._lock:
            if ticket in self._tabs:
                self._tabs[ticket].socket = socket

    def closed(self, ticket: str) -> None:
        with self._lock:
            self._tabs.pop(ticket, None)

    def lookup(self, ticket: str | None) -> _Tab | None:
        if not ticket:
            return None
        with self._lock:
            return self._tabs.get(ticket)

    def sockets_of(self, session_digest: str | None) -> list[WebSocket]:
        with self._lock:
            return [
                t.socket
                for t in self._tabs.values()
                if t.socket is not None and t.who.secret_digest == session_digest
            ]


class ServerAccess:
    """`web.access.AccessPort` over the tab registry and the audit log."""

    def __init__(self, app: Any) -> None:
        self._app = app

    def viewer(self, ticket: str | None) -> Any:
        from web.access import Viewer

        tab = _registry(self._app).lookup(ticket)
        if tab is None:
            return None
        return Viewer(
            name=tab.who.name,
            role=tab.who.role.value,
            may_drive=tab.who.allows(Role.OPERATOR),
            client=tab.client,
            ticket=ticket or "",
        )

    def record(self, viewer: Any, action: str, detail: str = "", outcome: str = "ok") -> None:
        sec = self._app.state.security
        if action == AuditAction.TARGET_SOURCE:
            who = Principal(viewer.name, Role(viewer.role), "session")
            before = sec.target_source_changed(who, viewer.client, "ui")
            if before is None:
                return
            detail = f"ui (before: {before or 'none'})"
        sec.audit.record(
            viewer.name, viewer.role, "session", viewer.client, action, detail, outcome
        )


def _registry(app: Any) -> TabRegistry:
    registry = getattr(app.state, "ui_tabs", None)
    if registry is None:
        registry = app.state.ui_tabs = TabRegistry()
    return registry


def attach(app: Any, ui: Any) -> None:
    """Put the started OperatorUI behind the login: it asks the registry who each tab is."""
    _registry(app)
    if hasattr(ui, "access"):
        ui.access.attach(ServerAccess(app))

    async def end_session(session_digest: str | None) -> None:
        for socket in _registry(app).sockets_of(session_digest):
            with contextlib.suppress(Exception):
                await socket.close(code=1008, reason="logged out")

    app.state.on_session_end = end_session


def _session(request: Any) -> Principal | None:
    secret = request.cookies.get(SESSION_COOKIE)
    return security_of(request).auth.session(secret) if secret else None


def _viser_port(request: Any) -> int | None:
    ui = request.app.state.services.runtime.ui
    try:
        return None if ui is None else int(ui.port)
    except Exception:
        return None


# pages ---------------------------------------------------------------------------------------
LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>replica: log in</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body { font-family: system-ui, sans-serif; display: grid; place-items: center; height: 100vh;
        margin: 0; background: #f4f5f7; }
 form { background: white; padding: 2rem; border-radius: 8px; width: 18rem;
        box-shadow: 0 1px 4px #0002; display: grid; gap: .75rem; }
 input, button { font-size: 1rem; padding: .5rem; }
 #error { color: #b00; min-height: 1.2em; }
</style></head>
<body><form id="login">
 <h2>replica</h2>
 <label>Name <input name="name" autocomplete="username" required></label>
 <label>Password <input name="password" type="password" autocomplete="current-password"
  required></label>
 <button type="submit">Log in</button>
 <div id="error" role="alert"></div>
</form>
<script>
document.getElementById("login").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const r = await fetch("/api/v1/login", {method: "POST",
    headers: {"Content-Type": "application/json"},
    body: JSON.stringify({name: f.get("name"), password: f.get("password")})});
  if (r.ok) { location.href = "/ui/"; return; }
  let msg = "login failed";
  try { msg = (await r.json()).error.message; } catch (_) {}
  document.getElementById("error").textContent = msg;
});
</script></body></html>
"""

LOGOUT_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>replica: log out</title></head>
<body><p id="state">Logging out…</p>
<script>
fetch("/api/v1/logout", {method: "POST"}).finally(() => { location.href = "/ui/login"; });
</script></body></html>
"""

_PAGE_HEADERS = {
    "Cache-Control": "no-store",
    "Content-Security-Policy": "default-src 'self'; script-src 'unsafe-inline'; "
    "style-src 'unsafe-inline'; frame-ancestors 'none'",
    "X-Frame-Options": "DENY",
}


@router.get("/ui/login")
async def login_page() -> HTMLResponse:
    return HTMLResponse(LOGIN_PAGE, headers=_PAGE_HEADERS)


@router.get("/ui/logout")
async def logout_page() -> HTMLResponse:
    return HTMLResponse(LOGOUT_PAGE, headers=_PAGE_HEADERS)


@router.get("/ui")
async def ui_root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/ui/{path:path}")
async def ui_files(path: str, request: Request) -> Response:
    if _session(request) is None:
        if path in ("", "index.html"):
            return RedirectResponse("/ui/login", status_code=303)
        return Response("login first", status_code=401, media_type="text/plain")
    port = _viser_port(request)
    if port is None:
        return Response("the operator UI is not running", status_code=503)
    client = getattr(request.app.state, "ui_http", None)
    if client is None:
        client = request.app.state.ui_http = httpx.AsyncClient(timeout=30)
    r = await client.get(f"http://127.0.0.1:{port}/{path}", params=request.query_params)
    headers = {k: v for k, v in r.headers.items() if k.lower() in _FORWARD_HEADERS}
    headers["X-Frame-Options"] = "DENY"
    return Response(r.content, status_code=r.status_code, headers=headers)


@router.websocket("/ui")
@router.websocket("/ui/")
async def ui_socket(ws: WebSocket) -> None:
    who = _session(ws)
    if who is None or not origin_allowed(ws):
        await ws.close(code=1008, reason="log in first")  # before accept: HTTP 403
        return
    port = _viser_port(ws)
    if port is None:
        await ws.close(code=1011, reason="the operator UI is not running")
        return
    import websockets

    client = "unknown" if ws.client is None else f"{ws.client.host}:{ws.client.port}"
    registry = _registry(ws.app)
    ticket = registry.issue(who, client)
    offered = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",")]
    offered = [p for p in offered if p]
    try:
        upstream = await websockets.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=offered or None,  # type: ignore[arg-type]
            additional_headers={TICKET_HEADER: ticket},
            max_size=None,
            compression=None,
            open_timeout=10,
        )
    except Exception as exc:
        registry.closed(ticket)
        log.warning("ui proxy: cannot reach the UI on port %s: %s", port, exc)
        await ws.close(code=1011, reason="the operator UI is not reachable")
        return
    await ws.accept(subprotocol=upstream.subprotocol)
    registry.opened(ticket, ws)
    try:
        await _pump(ws, upstream, who)
    finally:
        registry.closed(ticket)
        with contextlib.suppress(Exception):
            await upstream.close()
        with contextlib.suppress(Exception):
            await ws.close()


async def _pump(ws: WebSocket, upstream: Any, who: Principal) -> None:
    async def down() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)

    async def up() -> None:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    async def expiry() -> None:
        if who.expires_at is None:
            await asyncio.Event().wait()
        await asyncio.sleep(max(0.0, who.expires_at - time.time()))

    tasks = [asyncio.create_task(t()) for t in (down, up, expiry)]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def browser_session(app: Any, base_url: str, name: str, role: Role | str) -> dict[str, Any]:
    """A session for account `name` (made with `role`, without a password, when missing) as
    a browser cookie for `base_url` (Playwright's `add_cookies` shape): for tests and
    benchmarks that drive the UI without typing a password."""
    sec = app.state.security
    try:
        account = sec.accounts.get(name)
    except LookupError:
        account = sec.accounts.add(name, role, None)
    secret, expires_at = sec.accounts.open_session(account, sec.settings.session_ttl_s)
    return {
        "name": SESSION_COOKIE,
        "value": secret,
        "url": base_url,
        "httpOnly": True,
        "sameSite": "Strict",
        "expires": expires_at,
    }
