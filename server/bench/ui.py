"""`replica bench ui`: the control loop's rate with 0, 1, ... browsers on the operator UI.

The whole stack runs in this process (temp SQLite, demo cell, MuJoCo twin, loop, UI); each
browser is its own headless Debian chromium process with the UI open. The loop is engaged and
the primary target circles (as if an operator dragged the gizmo at 30 Hz), so the arms, the
follower targets and every browser's scene move all the time. Measured per setting over the
window: loop ticks per wall second, the loop's own rate estimate, tick p99, deadline misses per
second, and the UI's posing cost.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
CENTRE_M = np.array([0.6, 0.3, 1.15])
DOWN_WXYZ = [0.0, 1.0, 0.0, 0.0]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--browsers", default="0,1,3", help="comma-separated browser counts (default 0,1,3)"
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="window per setting [s]")
    parser.add_argument(
        "--cell", type=Path, default=None, metavar="FILE", help="cell file (default: the paper's)"
    )
    parser.add_argument("--warmup", type=float, default=3.0, help="settling time [s]")
    parser.add_argument("--radius", type=float, default=0.05, help="target circle radius [m]")
    parser.add_argument(
        "--switch-interval",
        type=float,
        default=None,
        help="sys.setswitchinterval for the whole run [s] (default: Python's 5 ms)",
    )
    parser.add_argument(
        "--viewport",
        default="1100x720",
        help="browser window WxH [px]; a tiny one separates the browsers' own rendering "
        "cost (same machine) from the server's cost of serving them (default 1100x720)",
    )
    parser.add_argument(
        "--browser-nice",
        type=int,
        default=0,
        help="nice value for the chromium processes (19: they get only CPU the loop leaves, "
        "as when operators' browsers run on other machines; default 0)",
    )
    parser.add_argument(
        "--no-baseline",
        dest="baseline",
        action="store_false",
        help="skip the first row (the same loop without the UI)",
    )
    add_output_arguments(parser)


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench ui: timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


class _Stack:
    """create_app served by uvicorn on a free loopback port, in a thread."""

    def __init__(self, data_dir: Path, ui: bool = True, cell: Path | None = None) -> None:
        import uvicorn

        from server.app import create_app
        from server.settings import load_settings

        settings = load_settings(
            data_dir=data_dir,
            port=0,
            ui_port=0,
            api_token="bench-ui-token-0123456789abcdef",
            log_level="warning",
            ui=ui,
            cell=cell,
        )
        self.ui = ui
        self.app = create_app(settings)
        self.server = uvicorn.Server(
            uvicorn.Config(
                self.app,
                host="127.0.0.1",
                port=0,
                log_level="warning",
                ws_per_message_deflate=False,  # as `replica serve`
            )
        )
        self.thread = threading.Thread(target=self.server.run, name="bench-ui-server", daemon=True)

    def __enter__(self) -> Any:
        self.thread.start()
        _wait(lambda: self.server.started or not self.thread.is_alive(), 120, "the server")
        if not self.server.started:
            raise RuntimeError("bench ui: the server did not start")
        services = self.app.state.services
        if services.runtime.loop is None or (self.ui and services.runtime.ui is None):
            raise RuntimeError(f"bench ui: loop or UI missing: {services.runtime.problems}")
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.base_url = f"http://127.0.0.1:{port}"
        return services

    def login(self) -> dict[str, Any]:
        """A session cookie of an operator account, for a browser on the UI (`/ui/`)."""
        from server.ui_proxy import browser_session

        return browser_session(self.app, self.base_url, "bench", "operator")

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


class _Driver:
    """Moves the primary target on a circle at 30 Hz through the TeleopService."""

    def __init__(self, teleop: Any, radius_m: float) -> None:
        self._teleop, self._radius = teleop, radius_m
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-ui-driver", daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(1 / 30):
            a = 2 * math.pi * 0.2 * (time.monotonic() - t0)
            p = CENTRE_M + self._radius * np.array([math.cos(a), math.sin(a), 0.0])
            # A refused target (e-stop) ends nothing: keep driving.
            with contextlib.suppress(Exception):
                self._teleop.set_primary_target(p.tolist(), DOWN_WXYZ)

    def __enter__(self) -> _Driver:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _browser_cpu_s() -> float:
    """CPU seconds used so far by every chromium process on the machine."""
    import psutil

    total = 0.0
    for proc in psutil.process_iter(["name"]):
        try:
            if "chrom" in (proc.info["name"] or ""):
                total += sum(proc.cpu_times()[:2])
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return total


def _renice_browsers(nice: int) -> None:
    import psutil

    for proc in psutil.process_iter(["name"]):
        try:
            if "chrom" not in (proc.info["name"] or ""):
                continue
            # Linux nice is per thread: renice every thread of the process.
            for thread in proc.threads():
                os.setpriority(os.PRIO_PROCESS, thread.id, nice)
        except (psutil.NoSuchProcess, psutil.AccessDenied, ProcessLookupError, PermissionError):
            continue


def _measure(services: Any, seconds: float) -> dict[str, float]:
    loop, ui = services.runtime.loop, services.runtime.ui
    stats = ui.stats if ui is not None else None
    import psutil

    me = psutil.Process()
    c0, b0 = sum(me.cpu_times()[:2]), _browser_cpu_s()
    s0, w0 = loop.snapshot(), time.monotonic()
    p0_ticks = stats.pose_ticks if stats else 0
    p0_s = stats.pose_s_total if stats else 0.0
    rates = []
    end = w0 + seconds
    while time.monotonic() < end:
        time.sleep(0.25)
        rates.append(loop.snapshot().rate_hz)
    s1, w1 = loop.snapshot(), time.monotonic()
    c1, b1 = sum(me.cpu_times()[:2]), _browser_cpu_s()
    wall = w1 - w0
    poses = stats.pose_ticks - p0_ticks if stats else 0
    pose_s = stats.pose_s_total - p0_s if stats else 0.0
    return {
        "ticks_per_s": (s1.seq - s0.seq) / wall,
        "rate_hz": float(np.mean(rates)),
        "tick_p99_ms": float(s1.tick_p99_ms),
        "misses_per_s": (s1.deadline_misses - s0.deadline_misses) / wall,
        "ui_pose_hz": poses / wall,
        "ui_pose_ms": 1e3 * pose_s / poses if poses else math.nan,
        "server_cores": (c1 - c0) / wall,
        "browser_cores": (b1 - b0) / wall,
        "fault": s1.fault,
        "clients": len(ui.server.get_clients()) if ui is not None else 0,
    }


def run(args: argparse.Namespace) -> int:
    counts = sorted({int(c) for c in str(args.browsers).split(",") if c.strip()})
    if not counts or counts[0] < 0:
        raise SystemExit("bench ui: --browsers needs counts >= 0, e.g. 0,1,3")
    results: list[dict[str, Any]] = []
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    if args.baseline:
        with tempfile.TemporaryDirectory(prefix="replica-bench-ui-") as tmp:
            with _Stack(Path(tmp), ui=False, cell=args.cell) as svc:
                svc.teleop.set_primary_target(CENTRE_M.tolist(), DOWN_WXYZ)
                svc.teleop.engage()
                with _Driver(svc.teleop, args.radius):
                    time.sleep(args.warmup)
                    results.append({"browsers": "no UI", **_measure(svc, args.seconds)})
                svc.teleop.disengage()
            print(f"bench ui: no UI: {results[-1]['ticks_per_s']:.1f} ticks/s", flush=True)
    with (
        tempfile.TemporaryDirectory(prefix="replica-bench-ui-") as tmp,
        (stack := _Stack(Path(tmp), cell=args.cell)) as svc,
    ):
        svc.teleop.set_primary_target(CENTRE_M.tolist(), DOWN_WXYZ)
        svc.teleop.engage()
        with _Driver(svc.teleop, args.radius):
            browsers = _Browsers(svc.runtime.ui, _viewport(args.viewport), args.browser_nice, stack)
            try:
                for n in counts:
                    browsers.resize(n)
                    time.sleep(args.warmup)
                    row = {"browsers": n, **_measure(svc, args.seconds)}
                    results.append(row)
                    print(f"bench ui: {n} browser(s): {row['ticks_per_s']:.1f} ticks/s", flush=True)
            finally:
                browsers.close()
        svc.teleop.disengage()
        rate = svc.settings.control.rate_hz
    headers = [
        "browsers",
        "ticks/s",
        "rate_hz",
        "p99 ms",
        "misses/s",
        "UI pose Hz",
        "UI pose ms",
        "server cores",
        "browser cores",
    ]
    rows = [
        [
            r["browsers"],
            r["ticks_per_s"],
            r["rate_hz"],
            r["tick_p99_ms"],
            r["misses_per_s"],
            r["ui_pose_hz"],
            r["ui_pose_ms"],
            r["server_cores"],
            r["browser_cores"],
        ]
        for r in results
    ]
    print(
        format_table(
            headers, rows, title=f"control loop with browsers on the UI (target {rate:g} Hz)"
        )
    )
    write_json(
        args.json,
        "ui",
        {
            "target_rate_hz": rate,
            "seconds": args.seconds,
            "switch_interval_s": sys.getswitchinterval(),
            "viewport": args.viewport,
            "browser_nice": args.browser_nice,
            "rows": results,
        },
    )
    return 0


def _viewport(text: str) -> dict[str, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"bench ui: --viewport must look like 1100x720, got {text!r}") from None
    if w < 100 or h < 100:
        raise SystemExit(f"bench ui: --viewport must be at least 100x100, got {text!r}")
    return {"width": w, "height": h}


class _Browsers:
    """Separate chromium processes, each with one UI tab."""

    def __init__(self, ui: Any, viewport: dict[str, int], nice: int = 0, stack: Any = None) -> None:
        from playwright.sync_api import sync_playwright

        self._viewport, self._nice = viewport, nice
        if not Path(CHROMIUM).exists():
            raise SystemExit(f"bench ui: {CHROMIUM} is not installed (Debian package chromium)")
        self._ui = ui
        self._stack = stack
        self._pw = sync_playwright().start()
        self._open: list[Any] = []

    def resize(self, n: int) -> None:
        while len(self._open) > n:
            self._open.pop().close()
        while len(self._open) < n:
            before = len(self._ui.server.get_clients())
            browser = self._pw.chromium.launch(
                executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS, timeout=60_000
            )
            self._open.append(browser)
            page = browser.new_page(viewport=self._viewport)
            # Through the login proxy, as an operator's browser reaches it.
            page.context.add_cookies([self._stack.login()])
            page.goto(f"{self._stack.base_url}/ui/", timeout=60_000)
            _wait(lambda b=before: len(self._ui.server.get_clients()) > b, 60, "the tab")
            if self._nice:
                _renice_browsers(self._nice)

    def close(self) -> None:
        self.resize(0)
        self._pw.stop()
