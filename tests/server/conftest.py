"""Fixtures: the real app (real SQLite in a temporary folder) behind httpx's ASGI transport,
and a real `replica serve` subprocess on a free loopback port."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.app import create_app
from server.child_process import ChildProcess
from server.settings import Settings, load_settings

REPO = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

LEFT = {
    "red": [0.79, 0.48, 1.02],
    "blue": [0.55, 0.16, 1.22],
    "green": [0.45, 0.41, 1.26],
    "yellow": [0.68, 0.24, 1.02],
}
RIGHT = {
    "red": [0.50, 0.20, 1.20],
    "blue": [0.70, 0.20, 1.20],
    "green": [0.70, 0.40, 1.20],
    "yellow": [0.50, 0.40, 1.20],
}


def workspace(name: str, robot: str, kps: dict[str, list[float]], **extra: Any) -> dict[str, Any]:
    return {
        "name": name,
        "robot": robot,
        "frame": "workspace",
        "keypoints": [{"name": k, "position": p} for k, p in kps.items()],
        **extra,
    }


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


def make_settings(tmp_path: Path, **overrides: Any) -> Settings:
    given = {
        "data_dir": tmp_path / "data",
        "ui": False,
        "loop": False,
        "demo": False,
        "api_token": TOKEN,
        # A coarse quality grid keeps fits fast in tests; the default is 0.02 m.
        "quality_spacing_m": 0.1,
        **overrides,
    }
    return load_settings(**given)


@asynccontextmanager
async def api(settings: Settings, headers: dict[str, str] | None = None) -> AsyncIterator[Any]:
    app = create_app(settings)
    async with (
        app.router.lifespan_context(app),
        httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app),
            base_url="http://replica",
            headers=AUTH if headers is None else headers,
            timeout=120,
        ) as client,
    ):
        client.app = app  # type: ignore[attr-defined]
        yield client


@pytest.fixture
async def client(tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    async with api(make_settings(tmp_path)) as c:
        yield c


@pytest.fixture
async def cell(client: httpx.AsyncClient) -> httpx.AsyncClient:
    """A client with the Experiment 1 workspaces `left` (left_arm) and `right` (right_arm)."""
    for body in (workspace("left", "left_arm", LEFT), workspace("right", "right_arm", RIGHT)):
        r = await client.post("/api/v1/workspaces", json=body)
        assert r.status_code == 201, r.text
    return client


class LiveServer:
    """`replica serve` in a subprocess; `url` is its REST base URL."""

    def __init__(
        self, data_dir: Path, *extra: str, env: dict[str, str | None] | None = None
    ) -> None:
        self.data_dir = data_dir
        self.args = [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--no-ui",
            "--no-loop",
            "--port",
            "0",
            "--data-dir",
            str(data_dir),
            *extra,
        ]
        given = {"REPLICA_API_TOKEN": TOKEN, "REPLICA_QUALITY_SPACING_M": "0.1", **(env or {})}
        merged = {**os.environ, **given}
        # A None value removes the variable (e.g. to let the server generate its token).
        self.env = {k: v for k, v in merged.items() if v is not None}
        self.child: ChildProcess | None = None
        self.url = ""

    @property
    def proc(self) -> subprocess.Popen[str] | None:
        return None if self.child is None else self.child.proc

    @property
    def output(self) -> list[str]:
        """Every line it printed (stdout and stderr), drained so the pipe never blocks it."""
        return [] if self.child is None else self.child.lines

    def start(self, timeout_s: float = 60.0) -> LiveServer:
        self.child = ChildProcess(self.args, "replica: ready", env=self.env, name="replica serve")
        self.child.wait_ready(timeout_s)
        m = self.child.search(r"REST (https?://\S+)/api/v1")
        if m is None:
            self.stop()
            raise AssertionError("replica serve printed no REST address:\n" + self.child.output())
        self.url = m.group(1)
        return self

    def kill(self) -> None:
        if self.child is not None:
            self.child.kill()

    def stop(self) -> int | None:
        return None if self.child is None else self.child.stop(15.0)


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    server = LiveServer(tmp_path / "data", "--no-demo").start()
    try:
        yield server
    finally:
        server.stop()
