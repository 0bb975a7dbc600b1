"""`replica bench load`: `replica serve` and its controller on the twin, under web load.

Phases (each `--duration` seconds after a 2 s warm-up, load generators in processes of their
own so the bench's GIL never paces them):

- `idle`: nothing but the loop;
- `ws`: targets at `--target-hz` over `WS /api/v1/stream` (with seq and stamp);
- `put`: the same over `PUT /api/v1/teleop/primary-target`;
- `load`: `put` plus 4 clients calling `POST /maps/{id}/evaluate` and 2 stream readers;
- `ui`: `load` plus the operator UI open in one headless Chromium.

Per phase: controller ticks/s and misses/s (from its decimated state key, which the bench reads
as a bare Zenoh subscriber), tick p99, PUT p50/p99 (client side, a keep-alive standard library
client) beside the same client's GET /healthz (the HTTP stack's floor), target -> joint command
p50/p99 (the controller's `target_age_ms`: from the sender's stamp to the command it produced;
over its last 2000 targets), e-stop -> all arms commanded zero (the request's send time to the
controllers' `estop_sent_s`; and the HTTP round trip), evaluations/s, and the machine floor: a
process that busy-waits the loop's median tick on the same schedule (SCHED_FIFO like the
controller) during the same load. `--scale` adds the multi-process run: one primary and 15
followers split over 2 controllers at 500 Hz. `--in-process` runs the same phases with the loop
inside serve (the baseline before the controller process).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json

TOKEN = "bench-load-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
HOME = (0.6, 0.3, 1.15)
DOWN = (0.0, 1.0, 0.0, 0.0)
PHASES = ("idle", "ws", "put", "load", "ui")


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--duration", type=float, default=20.0, help="seconds measured per phase")
    add("--phases", default=",".join(PHASES), help=f"comma list of {','.join(PHASES)}")
    add("--target-hz", type=float, default=100.0, help="rate of the streamed targets")
    add("--estops", type=int, default=20, help="e-stop samples per phase")
    add("--floor-s", type=float, default=6.0, help="machine floor seconds per phase (0: skip)")
    add("--in-process", action="store_true", help="loop inside serve (the baseline)")
    add("--scale", action="store_true", help="also 1 primary + 15 followers over 2 controllers")
    add("--scale-only", action="store_true", help="only the scale run")
    add_output_arguments(parser)


# ---------------------------------------------------------------- load generators (processes)
def _path(t: float) -> list[float]:
    """A slow 2 cm circle about HOME (0.2 Hz): the arms always move a little."""
    a = 2 * math.pi * 0.2 * t
    return [HOME[0] + 0.02 * math.cos(a), HOME[1] + 0.02 * math.sin(a), HOME[2]]


class Http:
    """A keep-alive HTTP/1.1 client of serve (the standard library's): the latency a lean
    frontend sees. httpx costs about 2 ms more per request on this machine (measured with
    both against the same serve), which is the client's time, not the server's."""

    def __init__(self, url: str) -> None:
        import http.client
        from urllib.parse import urlsplit

        parts = urlsplit(url)
        self._conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
        self._json = {"Content-Type": "application/json", **AUTH}

    def request(self, method: str, path: str, body: Any = None) -> tuple[int, bytes]:
        data = None if body is None else json.dumps(body).encode()
        self._conn.request(method, path, body=data, headers=self._json if data else AUTH)
        r = self._conn.getresponse()
        return r.status, r.read()

    def close(self) -> None:
        self._conn.close()


def _gen_put(url: str, rate: float, stop: Any, out: Any) -> None:
    """PUT targets at `rate`; every tenth period also a GET /healthz, the HTTP stack's floor
    (the same client, server, middleware and routing, no work)."""
    lat: list[float] = []
    floor: list[float] = []
    c = Http(url)
    period, t0 = 1.0 / rate, time.monotonic()
    nxt, n = t0, 0
    while not stop.is_set():
        body = {"position": _path(time.monotonic() - t0), "wxyz": list(DOWN)}
        s = time.perf_counter()
        c.request("PUT", "/api/v1/teleop/primary-target", body)
        lat.append(time.perf_counter() - s)
        n += 1
        if n % 10 == 0:
            s = time.perf_counter()
            c.request("GET", "/healthz")
            floor.append(time.perf_counter() - s)
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))
    c.close()
    out.put(("put", lat))
    out.put(("healthz", floor))


def _gen_ws(url: str, rate: float, stop: Any, out: Any) -> None:
    from websockets.sync.client import connect

    ws_url = url.replace("http://", "ws://") + f"/api/v1/stream?token={TOKEN}"
    sent = errors = 0
    with connect(ws_url) as ws:

        def drain() -> None:
            nonlocal errors
            with contextlib.suppress(Exception):
                for msg in ws:
                    if '"error"' in msg[:20]:
                        errors += 1

        threading.Thread(target=drain, daemon=True).start()
        period, t0 = 1.0 / rate, time.monotonic()
        nxt = t0
        while not stop.is_set():
            sent += 1
            msg = {
                "type": "target",
                "position": _path(time.monotonic() - t0),
                "wxyz": list(DOWN),
                "seq": sent,
                "stamp_s": time.time(),
            }
            ws.send(json.dumps(msg))
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
    out.put(("ws", {"sent": sent, "errors": errors}))


def _gen_eval(url: str, map_id: int, stop: Any, out: Any) -> None:
    import httpx

    n = 0
    rng = np.random.default_rng(n)
    with httpx.Client(base_url=url, headers=AUTH, timeout=30) as c:
        while not stop.is_set():
            p = [float(v) for v in np.array(HOME) + rng.uniform(-0.1, 0.1, 3)]
            if c.post(f"/api/v1/maps/{map_id}/evaluate", json={"position": p}).status_code == 200:
                n += 1
    out.put(("eval", n))


def _gen_reader(url: str, stop: Any, out: Any) -> None:
    from websockets.sync.client import connect

    n = 0
    with connect(url.replace("http://", "ws://") + f"/api/v1/stream?token={TOKEN}") as ws:
        while not stop.is_set():
            ws.recv(timeout=5)
            n += 1
    out.put(("reader", n))


def floor_main(work_s: float, rate_hz: float, duration_s: float, fifo: int | None) -> None:
    """The machine floor (printed as JSON): busy `work_s` per period on the controller's
    schedule (SCHED_FIFO `fifo` where allowed, timer slack 1 ns, the loop's skip rule)."""
    from sim.loop import ControlLoop

    if fifo is not None:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
    ControlLoop._tighten_timer_slack()
    period = 1.0 / rate_hz
    nxt = time.perf_counter()
    end = nxt + duration_s
    ticks = misses = 0
    while nxt < end:
        nxt += period
        start = time.perf_counter()
        while time.perf_counter() - start < work_s:
            pass
        now = time.perf_counter()
        ticks += 1
        misses += now > nxt
        if now > nxt + period:
            nxt = now
            continue
        if nxt > now:
            time.sleep(nxt - now)
    print(json.dumps({"ticks": ticks, "deadline_misses": misses}), flush=True)


def _floor(work_s: float, rate_hz: float, duration_s: float, fifo: int | None) -> dict[str, Any]:
    call = f"floor_main({work_s}, {rate_hz}, {duration_s}, {fifo})"
    code = f"from server.bench.load import floor_main; {call}"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    d["deadline_miss_rate"] = d["deadline_misses"] / max(d["ticks"], 1)
    d["work_ms"] = work_s * 1e3
    return d


# ---------------------------------------------------------------- the server under test
def cell_arm(name: str, role: str, origin: tuple[float, float, float]) -> dict[str, Any]:
    """A cell file's `[[arms]]` table: a UR5e with its workspace frame at `origin` (world)."""
    from sim.config import BASE_IN_WORKSPACE_M

    base = [o + b for o, b in zip(origin, BASE_IN_WORKSPACE_M, strict=True)]
    return {
        "name": name,
        "role": role,
        "model": "ur5e",
        "workspace": {"position": list(origin), "wxyz": [1.0, 0.0, 0.0, 0.0]},
        "base": {"position": base, "wxyz": [1.0, 0.0, 0.0, 0.0]},
    }


def cell_toml(table: dict[str, Any]) -> str:
    """A cell file (TOML, docs/cell.md) of `name` and `arms` tables of `cell_arm`'s shape:
    strings and numbers as JSON writes them are TOML too; poses become inline tables."""

    def value(v: Any) -> str:
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return json.dumps(v)

    lines = [f"name = {value(table['name'])}"]
    for arm in table["arms"]:
        lines += ["", "[[arms]]", *(f"{k} = {value(v)}" for k, v in arm.items())]
    return "\n".join(lines) + "\n"


class Serve:
    """`replica serve` in a child process (dies with this one), on the twin; `url` is its
    REST root. `extra`: more flags (e.g. `--cell FILE`)."""

    def __init__(
        self, data_dir: Path, link: str, in_process: bool, ui: bool, extra: tuple[str, ...] = ()
    ) -> None:
        from server.runtime import free_port

        args = [sys.executable, "-m", "server.cli", "serve", "--port", "0", "--data-dir"]
        args += [str(data_dir), "--ui-port", str(free_port()), *extra]
        if not ui:
            args.append("--no-ui")
        env = {
            **os.environ,
            "REPLICA_API_TOKEN": TOKEN,
            "REPLICA_CONTROLLER__LISTEN": json.dumps([link]),
            "REPLICA_CONTROLLER__IN_PROCESS": "true" if in_process else "false",
        }
        from server.child_process import ChildNotReadyError, ChildProcess

        self.child = ChildProcess(args, "replica: ready", env=env, name="replica serve")
        try:
            self.child.wait_ready(600.0)
        except ChildNotReadyError as exc:
            raise SystemExit(f"bench load: {exc}") from None
        rest, ui_url = (
            self.child.search(r"REST (http://\S+)/api/v1"),
            self.child.search(r"UI\s+(http://\S+)"),
        )
        if rest is None:
            self.stop()
            raise SystemExit("bench load: replica serve did not start:\n" + self.child.output())
        self.url = rest.group(1)
        self.ui_url = "" if ui_url is None else ui_url.group(1)

    def stop(self) -> None:
        self.child.stop(20.0)


class Watch:
    """Latest decimated state per controller, as a bare Zenoh subscriber."""

    def __init__(self, endpoint: str) -> None:
        from sim.zenoh_session import ZenohConfig, open_session

        self.latest: dict[str, dict[str, Any]] = {}
        # A client of serve's link (a router): it routes the children's keys to clients.
        self.session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))

        def on(sample: Any) -> None:
            d = json.loads(sample.payload.to_bytes())
            self.latest[d["controller"]] = d

        self.sub = self.session.declare_subscriber("replica/*/controller/*/state/slow", on)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _loop_stats(c: Any, watch: Watch | None) -> dict[str, dict[str, Any]]:
    if watch is not None and watch.latest:
        return {k: dict(v) for k, v in watch.latest.items()}
    s = c.get("/api/v1/teleop/state").json()
    loop = s.get("loop") or {}
    return {"in-process": {**loop, "seq": None, "wall_s": time.time()}}


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _estops(c: Any, url: str, watch: Watch | None, n: int) -> dict[str, Any]:
    rtt, zero = [], []
    http = Http(url)
    for _ in range(n):
        c.post("/api/v1/teleop/reset")
        c.post("/api/v1/teleop/engage")
        time.sleep(0.2)
        t0 = time.time()
        status, _ = http.request("POST", "/api/v1/teleop/estop")
        rtt.append((time.time() - t0) * 1e3)
        if watch is not None and status == 200:
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                sent = [s.get("estop_sent_s") or 0 for s in watch.latest.values()]
                if sent and min(sent) >= t0:
                    zero.append((max(sent) - t0) * 1e3)
                    break
                time.sleep(0.002)
    link_rtt, link_zero = [], []
    if watch is not None:
        # The same from any Zenoh client of the link, without the HTTP server in the path.
        for _ in range(n):
            c.post("/api/v1/teleop/reset")
            c.post("/api/v1/teleop/engage")
            time.sleep(0.2)
            t0 = time.time()
            replies = list(
                watch.session.get(
                    "replica/*/controller/*/command", payload='{"op": "estop"}', timeout=2.0
                )
            )
            link_rtt.append((time.time() - t0) * 1e3)
            sent = []
            for r in replies:
                with contextlib.suppress(Exception):
                    sent.append(json.loads(r.ok.payload.to_bytes())["estop_sent_s"])
            if sent and min(sent) >= t0:
                link_zero.append((max(sent) - t0) * 1e3)
    http.close()
    c.post("/api/v1/teleop/reset")
    c.post("/api/v1/teleop/engage")
    return {
        "estop_link_ms_p50": _pct(link_rtt, 50),
        "estop_link_ms_p99": _pct(link_rtt, 99),
        "estop_link_to_zero_ms_p50": _pct(link_zero, 50),
        "estop_link_to_zero_ms_p99": _pct(link_zero, 99),
        "estop_http_ms_p50": _pct(rtt, 50),
        "estop_http_ms_p99": _pct(rtt, 99),
        "estop_to_zero_ms_p50": _pct(zero, 50),
        "estop_to_zero_ms_p99": _pct(zero, 99),
        "estop_samples": len(rtt),
    }


def _phase(name: str, srv: Serve, watch: Watch | None, args: Any, map_id: int) -> dict:
    import httpx

    ctx = multiprocessing.get_context("spawn")
    stop, out = ctx.Event(), ctx.Queue()
    gens: list[Any] = []
    if name == "ws":
        gens.append(ctx.Process(target=_gen_ws, args=(srv.url, args.target_hz, stop, out)))
    if name in ("put", "load", "ui"):
        gens.append(ctx.Process(target=_gen_put, args=(srv.url, args.target_hz, stop, out)))
    if name in ("load", "ui"):
        gens += [ctx.Process(target=_gen_eval, args=(srv.url, map_id, stop, out)) for _ in range(4)]
        gens += [ctx.Process(target=_gen_reader, args=(srv.url, stop, out)) for _ in range(2)]
    browser = None
    if name == "ui":
        browser = _Browser(srv.ui_url)
    for g in gens:
        g.start()
    with httpx.Client(base_url=srv.url, headers=AUTH, timeout=30) as c:
        time.sleep(1.0)
        if name != "idle":
            c.post("/api/v1/teleop/reset")
            c.post("/api/v1/teleop/engage")
        time.sleep(2.0)
        a = _loop_stats(c, watch)
        t0 = time.monotonic()
        time.sleep(args.duration)
        b = _loop_stats(c, watch)
        dt = time.monotonic() - t0
        row: dict[str, Any] = {"phase": name, "duration_s": dt}
        ticks = misses = 0.0
        per: dict[str, Any] = {}
        for cid, sb in b.items():
            sa = a.get(cid, sb)
            if sb.get("seq") is not None:
                span = (sb["wall_s"] - sa["wall_s"]) or dt
                t = (sb["seq"] - sa["seq"]) / span
                m = (sb["deadline_misses"] - sa["deadline_misses"]) / span
            else:  # in-process: the rate and the miss count from GET state
                t = float(sb.get("rate_hz") or 0.0)
                m = (sb["deadline_misses"] - sa["deadline_misses"]) / dt
            lat = sb.get("latency") or {}
            per[cid] = {
                "ticks_per_s": t,
                "misses_per_s": m,
                "miss_rate": m / t if t else None,
                "tick_p99_ms": sb.get("tick_p99_ms"),
                "tick_p50_ms": sb.get("tick_p50_ms"),
                "target_to_command_ms_p50": lat.get("target_age_ms_p50"),
                "target_to_command_ms_p99": lat.get("target_age_ms_p99"),
                "arrival_to_command_ms_p50": lat.get("arrival_to_command_ms_p50"),
                "arrival_to_command_ms_p99": lat.get("arrival_to_command_ms_p99"),
                "sched_fifo": sb.get("sched_fifo"),
            }
            ticks, misses = ticks + t, misses + m
        row["controllers"] = per
        first = next(iter(per.values()))
        row.update(
            ticks_per_s=ticks,
            misses_per_s=misses,
            miss_rate=misses / ticks if ticks else None,
            tick_p99_ms=first["tick_p99_ms"],
            target_to_command_ms_p50=first["target_to_command_ms_p50"],
            target_to_command_ms_p99=first["target_to_command_ms_p99"],
            arrival_to_command_ms_p99=first["arrival_to_command_ms_p99"],
        )
        if args.estops > 0 and name != "idle":
            row.update(_estops(c, srv.url, watch, args.estops))
        if args.floor_s > 0:
            work = (first["tick_p50_ms"] or 0.3) / 1e3
            fifo = 10  # the loop's class in both layouts (controller.sched_fifo_priority)
            row["machine_floor"] = _floor(work, 500.0, args.floor_s, fifo)
    stop.set()
    results: dict[str, Any] = {"put": [], "healthz": [], "eval": 0, "reader": 0, "ws": None}
    putting = name in ("put", "load", "ui")  # its generator sends two results
    for _ in range(len(gens) + putting):
        kind, value = out.get(timeout=60)
        if kind in ("put", "healthz", "eval", "reader"):
            results[kind] += value
        else:
            results["ws"] = value
    for g in gens:
        g.join(10)
    if browser is not None:
        browser.close()
    put_ms = [v * 1e3 for v in results["put"]]
    healthz_ms = [v * 1e3 for v in results["healthz"]]
    whole = dt + 3.0 + (args.floor_s if args.floor_s > 0 else 0)
    row.update(
        put_ms_p50=_pct(put_ms, 50),
        put_ms_p99=_pct(put_ms, 99),
        puts=len(put_ms),
        healthz_ms_p50=_pct(healthz_ms, 50),
        healthz_ms_p99=_pct(healthz_ms, 99),
        evaluations_per_s=results["eval"] / whole if results["eval"] else 0.0,
        ws=results["ws"],
    )
    return row


class _Browser:
    """One headless Debian chromium with the operator UI open."""

    def __init__(self, url: str) -> None:
        from playwright.sync_api import sync_playwright

        from server.bench.ui import CHROMIUM, CHROMIUM_FLAGS

        self._pw = sync_playwright().start()
        self.browser = self._pw.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS, timeout=60_000
        )
        page = self.browser.new_page(viewport={"width": 1100, "height": 720})
        page.goto(url, timeout=60_000)
        time.sleep(5.0)  # the scene's meshes reach the tab

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.browser.close()
        self._pw.stop()


# ---------------------------------------------------------------- scale: 16 arms, 2 processes
def _scale(args: Any) -> dict[str, Any]:
    from server.lifeline import on_parent_death
    from server.runtime import cell_from_file, free_port
    from sim.controller.client import ClientConfig, ControllerClient
    from sim.zenoh_session import ZenohConfig

    table = {"name": "scale", "arms": [cell_arm("a00", "primary", (0.0, 0.0, 0.0))]}
    table["arms"] += [
        cell_arm(f"a{i:02d}", "follower", (1.5 * (i // 4), 0.8 * (i % 4), 0.0))
        for i in range(1, 16)
    ]
    tmp = Path(tempfile.mkdtemp(prefix="replica-scale-"))
    (tmp / "cell.json").write_text(json.dumps(table))
    cell = cell_from_file(tmp / "cell.json")
    arms = cell.arms
    groups = [",".join(a.name for a in arms[:8]), ",".join(a.name for a in arms[8:])]
    eps = [f"tcp/127.0.0.1:{free_port()}" for _ in groups]
    procs = []
    for i, (g, ep) in enumerate(zip(groups, eps, strict=True)):
        cmd = [sys.executable, "-m", "server.cli", "controller", "--cell", str(tmp / "cell.json")]
        cmd += ["--arms", g, "--id", f"s{i}", "--listen", ep, "--parent-pid", str(os.getpid())]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, preexec_fn=on_parent_death()))
    cfg = ClientConfig(zenoh=ZenohConfig(connect=tuple(eps)), command_timeout_s=5.0)
    client = ControllerClient(cell, cfg).start()
    try:
        if not client.wait_for_arms(300):
            raise SystemExit("bench load --scale: the controllers did not come up")
        stop = threading.Event()

        def stream() -> None:
            t0 = time.monotonic()
            while not stop.is_set():
                client.set_primary_target(_path(time.monotonic() - t0), DOWN)
                time.sleep(1.0 / args.target_hz)

        th = threading.Thread(target=stream, daemon=True)
        th.start()
        time.sleep(0.5)
        # A controller busy building its model may have gone quiet for a moment at start:
        # the latched CONTROLLER_LOST needs the reset an operator would do.
        client.reset()
        client.engage()
        time.sleep(2.0)
        a = client.states()
        time.sleep(args.duration)
        b = client.states()
        stop.set()
        th.join()
        for _ in range(3):  # the stream thread must see no closed publisher
            time.sleep(0.05)
        per = {}
        for cid, sb in b.items():
            sa = a[cid]
            span = sb["wall_s"] - sa["wall_s"]
            t = (sb["seq"] - sa["seq"]) / span
            m = (sb["deadline_misses"] - sa["deadline_misses"]) / span
            per[cid] = {
                "arms": len(sb["arms"]),
                "ticks_per_s": t,
                "misses_per_s": m,
                "miss_rate": m / t if t else None,
                "tick_p50_ms": sb.get("tick_p50_ms"),
                "tick_p99_ms": sb.get("tick_p99_ms"),
                "engaged": sb["engaged"],
                "fault": sb["fault"],
            }
        return {"arms": len(arms), "controllers": per}
    finally:
        client.close()
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(20)


# ---------------------------------------------------------------- main
def run(args: argparse.Namespace) -> int:
    import httpx

    from server.errors import ServerError
    from server.runtime import free_port

    phases = [p for p in str(args.phases).split(",") if p]
    bad = [p for p in phases if p not in PHASES]
    if bad:
        raise ServerError(f"--phases: {bad} are not phases ({', '.join(PHASES)})")
    if not (0 < args.duration <= 600 and 1 <= args.target_hz <= 1000):
        raise ServerError("--duration must be in (0, 600] s and --target-hz in [1, 1000]")
    results: dict[str, Any] = {
        "mode": "in-process" if args.in_process else "controller process",
        "target_hz": args.target_hz,
        "cpus": os.cpu_count(),
        "phases": [],
    }
    if not args.scale_only:
        link = f"tcp/127.0.0.1:{free_port()}"
        data = Path(tempfile.mkdtemp(prefix="replica-load-"))
        srv = Serve(data, link, args.in_process, ui="ui" in phases)
        watch = None if args.in_process else Watch(link)
        try:
            with httpx.Client(base_url=srv.url, headers=AUTH, timeout=60) as c:
                map_id = int(c.get("/api/v1/maps").json()["maps"][0]["id"])  # the demo's
            time.sleep(2.0)
            for name in phases:
                row = _phase(name, srv, watch, args, map_id)
                results["phases"].append(row)
                print(f"bench load: {name} done: {row['miss_rate']}", flush=True)
        finally:
            if watch is not None:
                watch.close()
            srv.stop()
        rows = [
            [
                r["phase"],
                r["ticks_per_s"],
                r["misses_per_s"],
                None if r["miss_rate"] is None else 100 * r["miss_rate"],
                None
                if "machine_floor" not in r
                else 100 * r["machine_floor"]["deadline_miss_rate"],
                r["tick_p99_ms"],
                r["put_ms_p50"],
                r["put_ms_p99"],
                r["healthz_ms_p99"],
                r["target_to_command_ms_p50"],
                r["target_to_command_ms_p99"],
                r.get("estop_to_zero_ms_p50"),
                r.get("estop_to_zero_ms_p99"),
                r.get("estop_http_ms_p99"),
                r.get("estop_link_to_zero_ms_p99"),
                r.get("estop_link_ms_p99"),
                r["evaluations_per_s"],
            ]
            for r in results["phases"]
        ]
        headers = [
            "phase", "ticks/s", "miss/s", "miss %", "floor %", "tick p99", "PUT p50", "PUT p99",
            "healthz p99", "tgt->cmd p50", "tgt->cmd p99", "estop->0 p50", "estop->0 p99",
            "estop http p99", "link estop->0 p99", "link estop p99", "eval/s",
        ]  # fmt: skip
        print(format_table(headers, rows, f"bench load ({results['mode']}), ms"))
        write_json(args.json, "load", results)  # the scale run below may fail on its own
    if args.scale or args.scale_only:
        try:
            results["scale"] = _scale(args)
        except Exception as exc:  # recorded, not lost with the phases above
            results["scale"] = {"error": f"{type(exc).__name__}: {exc}"}
            write_json(args.json, "load", results)
            raise
        srows = [
            [cid, v["arms"], v["ticks_per_s"], v["misses_per_s"], 100 * (v["miss_rate"] or 0),
             v["tick_p50_ms"], v["tick_p99_ms"], v["fault"]]
            for cid, v in results["scale"]["controllers"].items()
        ]  # fmt: skip
        print(
            format_table(
                ["controller", "arms", "ticks/s", "miss/s", "miss %", "p50", "p99", "fault"],
                srows,
                "scale: 1 primary + 15 followers over 2 controllers, 500 Hz",
            )
        )
    write_json(args.json, "load", results)
    return 0
