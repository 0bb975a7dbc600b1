"""`replica serve --tls-cert --tls-key`: HTTPS and WSS with a certificate made here."""

from __future__ import annotations

import asyncio
import json
import ssl

import httpx
import pytest
import websockets

from tests.certs import TestCA
from tests.server.conftest import AUTH, TOKEN, LiveServer


@pytest.fixture
def tls_server(tmp_path):
    ca = TestCA(tmp_path / "pki")
    leaf = ca.issue("replica-server")
    server = LiveServer(
        tmp_path / "data", "--no-demo", "--tls-cert", str(leaf.cert), "--tls-key", str(leaf.key)
    ).start()
    try:
        yield server, ca
    finally:
        server.stop()


def test_https_and_wss_round_trip(tls_server):
    server, ca = tls_server
    assert server.url.startswith("https://127.0.0.1:")
    context = ssl.create_default_context(cafile=str(ca.cert))
    with httpx.Client(verify=context, timeout=30) as c:
        assert c.get(f"{server.url}/readyz").json()["ready"] is True
        r = c.get(f"{server.url}/api/v1/teleop/state", headers=AUTH)
        assert r.status_code == 200 and "robots" in r.json()
        # Login over TLS: the session cookie is Secure.
        r = c.post(f"{server.url}/api/v1/login", json={"name": "admin", "password": "x" * 8})
        assert r.status_code == 401  # the bootstrap admin has no password; only its token
    # An unverified client is refused: the server's certificate is checked.
    with pytest.raises(httpx.ConnectError), httpx.Client(timeout=10) as c:
        c.get(f"{server.url}/healthz")
    # Plain HTTP to the TLS port gets no answer.
    plain = server.url.replace("https://", "http://")
    with pytest.raises(httpx.HTTPError), httpx.Client(timeout=10) as c:
        c.get(f"{plain}/healthz")

    async def stream() -> dict:
        wss = server.url.replace("https://", "wss://") + f"/api/v1/stream?token={TOKEN}"
        async with websockets.connect(wss, ssl=context, open_timeout=20) as ws:
            return json.loads(await asyncio.wait_for(ws.recv(), 20))

    message = asyncio.run(stream())
    assert message["type"] == "state" and "engaged" in message


def test_the_session_cookie_is_secure_under_tls(tls_server, tmp_path):
    server, ca = tls_server
    import subprocess
    import sys

    subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "users",
            "--data-dir",
            str(server.data_dir),
            "add",
            "olga",
            "--role",
            "operator",
        ],
        input="correct horse battery\n",
        text=True,
        check=True,
        capture_output=True,
    )
    context = ssl.create_default_context(cafile=str(ca.cert))
    with httpx.Client(verify=context, timeout=30) as c:
        r = c.post(
            f"{server.url}/api/v1/login",
            json={"name": "olga", "password": "correct horse battery"},
        )
        assert r.status_code == 200, r.text
        cookie = r.headers["set-cookie"].lower()
        assert "secure" in cookie and "httponly" in cookie and "samesite=strict" in cookie


def test_the_stream_takes_account_tokens_until_revoked(live_server):
    """`WS /api/v1/stream` with an account's token; a revoked token is refused."""
    import websockets.sync.client as ws_client

    with httpx.Client(base_url=live_server.url, headers=AUTH, timeout=30) as c:
        created = c.post("/api/v1/tokens", json={"label": "stream"}).json()
    url = live_server.url.replace("http://", "ws://") + "/api/v1/stream"
    with ws_client.connect(f"{url}?token={created['token']}", open_timeout=20) as ws:
        assert json.loads(ws.recv(timeout=20))["type"] == "state"
    with httpx.Client(base_url=live_server.url, headers=AUTH, timeout=30) as c:
        assert c.delete(f"/api/v1/tokens/{created['id']}").status_code == 200
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        ws_client.connect(f"{url}?token={created['token']}", open_timeout=20)
    assert refused.value.response.status_code == 403
    # A session cookie counts only from a page of this server (Origin).
    with pytest.raises(websockets.exceptions.InvalidStatus):
        ws_client.connect(
            url,
            open_timeout=20,
            origin="http://evil.example",
            additional_headers={"Cookie": "replica_session=whatever-it-is-0123456789"},
        )
