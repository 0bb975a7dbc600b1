"""`replica record --name NAME [--task TEXT] [--robots a,b] [--duration S]`: record an episode
on a running `replica serve` through its REST API (Ctrl-C or --duration stops it).

Prints one JSON line with the stopped episode (id, frames, dropped, bytes). `--keep` or
`--discard` decides what happens to it; without either it stays `stopped`, to be decided
later (UI or REST).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--name", required=True, help="episode name (letters, digits, _.-)")
    add("--task", default="", help="what the demonstration shows (LeRobot's task text)")
    add("--robots", help="comma-separated arms to record (default: all)")
    add("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    add("--url", default="http://127.0.0.1:8000", help="the server's REST base URL")
    add("--token", help="API token (default: REPLICA_API_TOKEN, else DATA_DIR/api_token)")
    add("--data-dir", type=Path, default=Path("data"), help="where the server keeps its token")
    decide = parser.add_mutually_exclusive_group()
    decide.add_argument("--keep", action="store_true", help="keep the episode when stopped")
    decide.add_argument("--discard", action="store_true", help="discard it when stopped")


def _token(args: argparse.Namespace) -> str:
    from server.errors import SettingsError

    if args.token:
        return str(args.token)
    env = os.environ.get("REPLICA_API_TOKEN")
    if env:
        return env
    path = args.data_dir / "api_token"
    if path.is_file():
        return path.read_text().strip()
    raise SettingsError("token: pass --token, set REPLICA_API_TOKEN, or point --data-dir at it")


def _call(client: Any, method: str, url: str, **kw: Any) -> dict[str, Any]:
    import httpx

    from server.errors import ServerError

    try:
        r = client.request(method, url, **kw)
    except httpx.HTTPError as exc:
        raise ServerError(f"url: cannot reach the server ({exc})") from None
    if r.status_code >= 400:
        try:
            msg = r.json()["error"]["message"]
        except (ValueError, KeyError, TypeError):
            msg = r.text
        raise ServerError(f"server answered {r.status_code}: {msg}")
    return r.json()


def run(args: argparse.Namespace) -> int:
    import httpx

    from server.errors import InvalidInputError

    if args.duration is not None and not args.duration > 0:
        raise InvalidInputError("duration: must be > 0 seconds")
    headers = {"Authorization": f"Bearer {_token(args)}"}
    body: dict[str, Any] = {"name": args.name, "task": args.task}
    if args.robots:
        body["robots"] = [r for r in args.robots.split(",") if r]
    base = args.url.rstrip("/") + "/api/v1/recordings"
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with httpx.Client(headers=headers, timeout=60) as c:
        rec = _call(c, "POST", base, json=body)
        print(f"record: recording {rec['id']} ({rec['name']}); Ctrl-C stops", flush=True)
        end = None if args.duration is None else time.monotonic() + args.duration
        while not done.is_set() and (end is None or time.monotonic() < end):
            done.wait(0.1 if end is None else min(0.1, max(0.0, end - time.monotonic())))
        rec = _call(c, "POST", f"{base}/{rec['id']}/stop")
        if args.keep:
            rec = _call(c, "POST", f"{base}/{rec['id']}/keep")
        elif args.discard:
            rec = _call(c, "POST", f"{base}/{rec['id']}/discard")
    print(json.dumps({k: rec[k] for k in ("id", "name", "status", "frames", "dropped", "bytes")}))
    return 0
