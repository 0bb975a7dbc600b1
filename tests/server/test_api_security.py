import os
import stat
import subprocess
import sys

import pytest

from server.auth import resolve_token, token_path
from tests.server.conftest import REPO, api, make_settings

pytestmark = pytest.mark.anyio


def _concrete(path: str) -> str:
    return (
        path.replace("{name}", "w")
        .replace("{keypoint}", "k")
        .replace("{id}", "1")
        .replace("{robot}", "r")
    )


async def test_every_api_route_needs_the_token(tmp_path):
    async with api(make_settings(tmp_path), headers={}) as c:
        paths = c.app.openapi()["paths"]
        routes = [
            (method.upper(), path)
            for path, ops in paths.items()
            if path.startswith("/api/v1") and path != "/api/v1/login"
            for method in ops
        ]
        assert len(routes) >= 15
        for method, path in routes:
            for headers in (
                {},
                {"Authorization": "Bearer wrong-token-000000"},
                {"Authorization": "Basic x"},
            ):
                r = await c.request(method, _concrete(path), headers=headers, json={})
                assert r.status_code == 401, (method, path, r.status_code)
                assert r.json()["error"]["code"] == "unauthorized"
                assert r.headers["www-authenticate"] == "Bearer"


async def test_the_right_token_under_another_scheme_is_refused(tmp_path):
    """Only `Bearer <token>` (scheme case-insensitive, RFC 9110) opens the API: the right
    token sent bare, as Basic, Token or glued to the scheme is a 401."""
    from tests.server.conftest import TOKEN

    async with api(make_settings(tmp_path), headers={}) as c:
        for value in (f"Bearer {TOKEN}", f"bearer {TOKEN}", f"BEARER  {TOKEN}"):
            r = await c.get("/api/v1/workspaces", headers={"Authorization": value})
            assert r.status_code == 200, value
        for value in (TOKEN, f"Basic {TOKEN}", f"Token {TOKEN}", f"Bearer{TOKEN}", f"X {TOKEN}"):
            r = await c.get("/api/v1/workspaces", headers={"Authorization": value})
            assert r.status_code == 401, value
            assert r.json()["error"]["code"] == "unauthorized"


async def test_health_needs_no_token(tmp_path):
    async with api(make_settings(tmp_path), headers={}) as c:
        assert (await c.get("/healthz")).json() == {"status": "ok"}
        r = await c.get("/readyz")
        assert r.status_code == 200
        assert r.json()["ready"] is True and r.json()["store"] is True and r.json()["loop"] is None


async def test_readyz_is_503_when_the_configured_loop_does_not_run(tmp_path):
    async with api(make_settings(tmp_path), headers={}) as c:
        svc = c.app.state.services
        object.__setattr__(svc, "settings", svc.settings.model_copy(update={"loop": True}))
        r = await c.get("/readyz")
        assert r.status_code == 503 and r.json()["loop"] is False


async def test_bodies_over_the_limit_are_413(client):
    big = b'{"name": "w", "robot": "a", "frame": "' + b"x" * (1 << 20) + b'"}'
    r = await client.post(
        "/api/v1/workspaces", content=big, headers={"content-type": "application/json"}
    )
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"

    async def chunks():
        for _ in range(40):
            yield b"x" * 32768

    r = await client.post("/api/v1/workspaces", content=chunks())
    assert r.status_code == 413


async def test_malformed_json_is_422(client):
    r = await client.post(
        "/api/v1/workspaces", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and r.json()["error"]["code"] == "validation_error"


async def test_unknown_route_and_method_use_the_error_body(client):
    r = await client.get("/api/v1/nothing")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = await client.patch("/api/v1/workspaces")
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"


async def test_cors_closed_by_default_and_open_when_configured(tmp_path):
    pre = {"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"}
    async with api(make_settings(tmp_path)) as c:
        r = await c.options("/api/v1/workspaces", headers=pre)
        assert "access-control-allow-origin" not in r.headers
    ok = {"Origin": "http://ui.local", "Access-Control-Request-Method": "GET"}
    async with api(make_settings(tmp_path, cors_origins=["http://ui.local"])) as c:
        r = await c.options("/api/v1/workspaces", headers=ok)
        assert r.headers["access-control-allow-origin"] == "http://ui.local"


def test_token_is_generated_once_with_mode_0600(tmp_path):
    settings = make_settings(tmp_path, api_token=None)
    token, generated = resolve_token(settings)
    assert generated and len(token) >= 32
    mode = stat.S_IMODE(os.stat(token_path(settings)).st_mode)
    assert mode == 0o600
    assert resolve_token(settings) == (token, False)


def test_a_configured_token_is_never_reported_as_generated(tmp_path):
    settings = make_settings(tmp_path, api_token="  configured-token-0123456789  ")
    assert resolve_token(settings) == ("configured-token-0123456789", False)
    assert not token_path(settings).exists()


def test_the_token_is_generated_in_a_data_dir_whose_parents_do_not_exist(tmp_path):
    settings = make_settings(tmp_path, api_token=None, data_dir=tmp_path / "a" / "b" / "data")
    token, generated = resolve_token(settings)
    assert generated and token_path(settings).read_text().strip() == token


def test_a_widened_token_file_is_narrowed_again_and_a_short_one_refused(tmp_path):
    from server.errors import SettingsError

    settings = make_settings(tmp_path, api_token=None)
    token, _ = resolve_token(settings)
    path = token_path(settings)
    path.chmod(0o644)  # someone widened it
    assert resolve_token(settings) == (token, False)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    path.write_text("x" * 16 + "\n")  # MIN_TOKEN_CHARS: the shortest accepted
    assert resolve_token(settings) == ("x" * 16, False)
    path.write_text("x" * 15 + "\n")
    with pytest.raises(SettingsError, match=r"api_token: .* holds no valid token"):
        resolve_token(settings)


async def test_generated_token_guards_the_api(tmp_path):
    settings = make_settings(tmp_path, api_token=None)
    token, _ = resolve_token(settings)
    async with api(settings, headers={"Authorization": f"Bearer {token}"}) as c:
        assert (await c.get("/api/v1/workspaces")).status_code == 200
        bad = await c.get("/api/v1/workspaces", headers={"Authorization": "Bearer x" * 5})
        assert bad.status_code == 401


def test_no_loop_no_ui_imports_neither_viser_nor_zenoh(tmp_path):
    # The capture routers import sim (and so MuJoCo); the UI and the robot link stay out of a
    # server that runs neither.
    banned = ("viser", "zenoh")
    code = (
        "import sys, asyncio\n"
        "from server.app import create_app\n"
        "from server.settings import load_settings\n"
        f"s = load_settings(data_dir={str(tmp_path)!r}, ui=False, loop=False, demo=False)\n"
        "app = create_app(s)\n"
        "async def main():\n"
        "    async with app.router.lifespan_context(app):\n"
        "        pass\n"
        "asyncio.run(main())\n"
        f"bad = [m for m in {banned!r} if m in sys.modules]\n"
        "print(bad)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"
