"""`replica bench api`: REST latency and throughput over real HTTP on loopback.

Starts its own `replica serve --no-ui` on a free port (temporary data folder, demo cell) or
uses the server named by `--url` (creating and afterwards deleting its own workspaces and
maps). Measures single-pose evaluate latency, evaluate throughput from several clients,
batch throughput, fit latency per method, and evaluate latency while TA-DIFF fits run.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import secrets
import shutil
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json
from server.child_process import ChildNotReadyError, ChildProcess
from server.errors import ServerError

TARGETS = {
    "evaluate_p50_ms": ("<=", 2.0),
    "evaluate_p99_ms": ("<=", 10.0),
    "evaluations_per_s": (">=", 1000.0),
    "evaluate_p99_during_fit_ms": ("<=", 20.0),
}
# Experiment 1 keypoints (see server/demo.py), the cell every fit here uses.
LEFT = {"red": (0.79, 0.48, 1.02), "blue": (0.55, 0.16, 1.22), "green": (0.45, 0.41, 1.26),
        "yellow": (0.68, 0.24, 1.02)}  # fmt: skip
RIGHT = {"red": (0.50, 0.20, 1.20), "blue": (0.70, 0.20, 1.20), "green": (0.70, 0.40, 1.20),
         "yellow": (0.50, 0.40, 1.20)}  # fmt: skip
BOX_LO, BOX_HI = np.array([0.45, 0.16, 1.02]), np.array([0.79, 0.48, 1.26])


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--url", help="benchmark this running server (default: start one on a free port)")
    add("--token", help="API token for --url (default: REPLICA_API_TOKEN)")
    add("--requests", type=int, default=1000, help="single-pose requests for latency")
    add("--clients", type=int, default=8, help="concurrent clients for throughput")
    add("--duration-s", type=float, default=5.0, help="length of the throughput run [s]")
    add("--batch", type=int, default=1000, help="poses per batch request")
    add("--fit-repeats", type=int, default=3, help="fits per method (median reported)")
    add("--methods", nargs="*", default=None, help="methods to fit (default: all)")
    add("--seed", type=int, default=0)
    add("--no-loop", action="store_true", help="start the own server without the control loop")
    add(
        "--cell",
        type=Path,
        default=None,
        metavar="FILE",
        help="cell file of the own server "
        "(its primary and first follower get the workspaces; default: the paper's)",
    )
    add_output_arguments(parser)


def _keypoints_or(arm: Any, default: dict[str, Any]) -> dict[str, Any]:
    """The arm's cell keypoints when it has the Experiment 1 names, else the paper's."""
    if all(k in arm.keypoints for k in default):
        return {k: [float(v) for v in arm.keypoints[k]] for k in default}
    return default


class Api:
    """A minimal keep-alive HTTP client (http.client): little client-side overhead."""

    def __init__(self, url: str, token: str, timeout_s: float = 120.0) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        self.headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        self.timeout_s = timeout_s
        self._conn: http.client.HTTPConnection | None = None

    def request(self, method: str, path: str, body: Any = None) -> tuple[int, Any]:
        payload = None if body is None else json.dumps(body).encode()
        for attempt in range(2):
            if self._conn is None:
                self._conn = http.client.HTTPConnection(
                    self.host, self.port, timeout=self.timeout_s
                )
            try:
                self._conn.request(method, path, payload, self.headers)
                resp = self._conn.getresponse()
                data = resp.read()
            except (ConnectionError, http.client.HTTPException):
                self.close()
                if attempt:
                    raise
                continue
            return resp.status, (json.loads(data) if data else None)
        raise AssertionError("unreachable")

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


@dataclass
class Server:
    url: str
    token: str
    child: ChildProcess | None = None
    data_dir: Path | None = None

    def stop(self) -> None:
        if self.child is not None:
            self.child.stop(20.0)
        if self.data_dir is not None:
            shutil.rmtree(self.data_dir, ignore_errors=True)


def start_server(*extra: str, timeout_s: float = 180.0) -> Server:
    """`replica serve --no-ui --port 0` in a temporary data folder; waits until ready."""
    data_dir = Path(tempfile.mkdtemp(prefix="replica-bench-"))
    token = secrets.token_urlsafe(24)
    env = {**os.environ, "REPLICA_API_TOKEN": token}
    cmd = [sys.executable, "-m", "server.cli", "serve", "--no-ui", "--port", "0"]
    cmd += ["--data-dir", str(data_dir), "--log-level", "warning", *extra]
    child = ChildProcess(cmd, "replica: ready", env=env, name="replica serve")
    server = Server(url="", token=token, child=child, data_dir=data_dir)
    try:
        child.wait_ready(timeout_s)
    except ChildNotReadyError as exc:
        server.stop()
        raise ServerError(f"bench api: {exc}") from None
    m = child.search(r"REST (http://\S+)/api/v1")
    if m is None:
        server.stop()
        raise ServerError("bench api: replica serve printed no REST address:\n" + child.output())
    server.url = m.group(1)
    return server


def _pct(samples_s: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples_s) * 1e3, q)) if samples_s else float("nan")


def _points(rng: np.random.Generator, n: int) -> list[list[float]]:
    return rng.uniform(BOX_LO, BOX_HI, size=(n, 3)).round(6).tolist()


def _evaluate_latencies(api: Api, map_id: int, points: list[list[float]]) -> list[float]:
    path = f"/api/v1/maps/{map_id}/evaluate"
    out = []
    for p in points:
        t0 = time.perf_counter()
        status, _ = api.request("POST", path, {"position": p, "wxyz": [1.0, 0.0, 0.0, 0.0]})
        out.append(time.perf_counter() - t0)
        if status != 200:
            raise ServerError(f"bench api: evaluate answered {status}")
    return out


def _throughput(url: str, token: str, map_id: int, clients: int, duration_s: float, seed: int):
    counts = [0] * clients
    errors = [0] * clients
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def worker(i: int) -> None:
        api = Api(url, token)
        pts = _points(np.random.default_rng(seed + i), 256)
        path = f"/api/v1/maps/{map_id}/evaluate"
        api.request("POST", path, {"position": pts[0]})
        start.wait()
        k = 0
        while time.perf_counter() < stop_at[0]:
            status, _ = api.request("POST", path, {"position": pts[k % len(pts)]})
            k += 1
            if status == 200:
                counts[i] += 1
            else:
                errors[i] += 1
        api.close()

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + 1e9
    start.wait()
    t0 = time.perf_counter()
    stop_at[0] = t0 + duration_s
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return sum(counts) / elapsed, sum(errors)


def _fit(api: Api, primary: str, follower: str, method: str) -> tuple[float, int, Any]:
    t0 = time.perf_counter()
    status, body = api.request(
        "POST", "/api/v1/maps", {"primary": primary, "follower": follower, "method": method}
    )
    return time.perf_counter() - t0, status, body


def _during_fit(url: str, token: str, names: tuple[str, str], map_id: int, seed: int):
    """Evaluate latency sampled only while a TA-DIFF fit is in flight."""
    busy = threading.Event()
    done = threading.Event()
    fits: list[tuple[float, int]] = []
    created: list[int] = []

    def fitter() -> None:
        api = Api(url, token)
        for _ in range(2):
            busy.set()
            dt, status, body = _fit(api, names[0], names[1], "tadiff")
            busy.clear()
            fits.append((dt, status))
            if status == 201:
                created.append(body["id"])
        api.close()
        done.set()

    api = Api(url, token)
    path = f"/api/v1/maps/{map_id}/evaluate"
    pts = _points(np.random.default_rng(seed), 512)
    api.request("POST", path, {"position": pts[0]})
    thread = threading.Thread(target=fitter)
    thread.start()
    samples: list[float] = []
    k = 0
    while not done.is_set():
        in_fit = busy.is_set()
        t0 = time.perf_counter()
        api.request("POST", path, {"position": pts[k % len(pts)], "wxyz": [1.0, 0, 0, 0]})
        dt = time.perf_counter() - t0
        k += 1
        if in_fit and busy.is_set():
            samples.append(dt)
        time.sleep(0.002)  # an operator's stream, not a flood: ~300-500 requests/s
    thread.join()
    api.close()
    return samples, fits, created


def run(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    own = args.url is None
    if own:
        flags = (["--no-loop"] if args.no_loop else []) + (
            ["--cell", str(args.cell)] if args.cell is not None else []
        )
        server = start_server(*flags)
    else:
        token = args.token or os.environ.get("REPLICA_API_TOKEN")
        if not token:
            raise ServerError("bench api: --url needs --token or REPLICA_API_TOKEN")
        server = Server(url=args.url.rstrip("/"), token=token)
    api = Api(server.url, server.token)
    tag = secrets.token_hex(3)
    names = (f"bench{tag}-left", f"bench{tag}-right")
    maps_made: list[int] = []
    try:
        from sim.cell_file import load_cell

        cell = load_cell(args.cell, check=False)
        lead = cell.primary
        follow = cell.followers[0] if cell.followers else lead
        pairs = (
            (names[0], lead.name, _keypoints_or(lead, LEFT)),
            (names[1], follow.name, _keypoints_or(follow, RIGHT)),
        )
        for name, robot, kps in pairs:
            body = {
                "name": name,
                "robot": robot,
                "frame": "workspace",
                "keypoints": [{"name": k, "position": list(p)} for k, p in kps.items()],
            }
            status, answer = api.request("POST", "/api/v1/workspaces", body)
            if status != 201:
                raise ServerError(f"bench api: cannot create workspace {name}: {answer}")
        # Fit latency per method (the first fit of each also warms up its code paths).
        import mapping

        methods = args.methods or list(mapping.METHODS)
        fit_ms: dict[str, float | None] = {}
        fit_notes: dict[str, str] = {}
        by_method: dict[str, list[int]] = {}
        inner: dict[str, list[float]] = {}  # the fit's own fit_s, without quality and HTTP
        for method in methods:
            times = []
            for _ in range(max(1, args.fit_repeats) + 1):
                dt, status, body = _fit(api, names[0], names[1], method)
                if status != 201:
                    fit_notes[method] = f"{status}: {(body or {}).get('error', {}).get('message')}"
                    break
                maps_made.append(body["id"])
                by_method.setdefault(method, []).append(body["id"])
                times.append(dt)
                inner.setdefault(method, []).append(float(body["report"].get("fit_s") or 0.0))
            # Drop the first (warm-up: numba compilation, caches) when there are repeats.
            kept = times[1:] if len(times) > 1 else times
            fit_ms[method] = (
                statistics.median(kept) * 1e3 if kept and method not in fit_notes else None
            )
        tadiff_maps = by_method.get("tadiff") or []
        eval_map = tadiff_maps[0] if tadiff_maps else (maps_made[0] if maps_made else None)
        if eval_map is None:
            raise ServerError(f"bench api: no method could fit the demo cell: {fit_notes}")

        # Single-pose latency.
        _evaluate_latencies(api, eval_map, _points(rng, 50))
        lat = _evaluate_latencies(api, eval_map, _points(rng, args.requests))
        # Throughput from several clients.
        per_s, errors = _throughput(
            server.url, server.token, eval_map, args.clients, args.duration_s, args.seed
        )
        # Batch throughput.
        batch_pts = _points(rng, args.batch)
        path = f"/api/v1/maps/{eval_map}/evaluate"
        batch_times = []
        for _ in range(6):
            t0 = time.perf_counter()
            status, _ = api.request("POST", path, {"poses": [{"position": p} for p in batch_pts]})
            batch_times.append(time.perf_counter() - t0)
        batch_per_s = args.batch / statistics.median(batch_times[1:])
        _, ready = api.request("GET", "/readyz")
        # Latency while TA-DIFF fits run.
        during, fits, created = _during_fit(server.url, server.token, names, eval_map, args.seed)
        maps_made.extend(created)
    finally:
        if not own:
            for map_id in maps_made:
                api.request("DELETE", f"/api/v1/maps/{map_id}")
            for name in names:
                api.request("DELETE", f"/api/v1/workspaces/{name}?cascade=true")
        api.close()
        server.stop()

    results: dict[str, Any] = {
        "evaluate_p50_ms": _pct(lat, 50),
        "evaluate_p99_ms": _pct(lat, 99),
        "evaluations_per_s": per_s,
        "evaluate_p99_during_fit_ms": _pct(during, 99),
        "fit_ms": fit_ms,
        "batch_poses_per_s": batch_per_s,
        "details": {
            "requests": len(lat),
            "clients": args.clients,
            "throughput_errors": errors,
            "batch_size": args.batch,
            "during_fit_samples": len(during),
            "during_fit_p50_ms": _pct(during, 50),
            "tadiff_fits_during_ms": [dt * 1e3 for dt, _ in fits],
            "fit_failures": fit_notes,
            "fit_only_ms": {m: statistics.median(v[1:] or v) * 1e3 for m, v in inner.items()},
            "loop_running": (ready or {}).get("loop"),
            "server": "own (replica serve --no-ui)" if own else server.url,
        },
        "targets": {k: f"{op} {v:g}" for k, (op, v) in TARGETS.items()},
    }
    rows = []
    for key, (op, target) in TARGETS.items():
        value = results[key]
        ok = value <= target if op == "<=" else value >= target
        rows.append([key, value, f"{op} {target:g}", "ok" if ok else "MISS"])
    rows.append(["batch_poses_per_s", batch_per_s, "-", "-"])
    for method, ms in fit_ms.items():
        rows.append([f"fit_ms[{method}]", ms, "-", fit_notes.get(method, "-")[:60]])
    print(format_table(["metric", "value", "target", "result"], rows, title="replica bench api"))
    write_json(args.json, "api", results)
    return 0
