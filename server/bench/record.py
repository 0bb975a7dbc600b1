"""`replica bench record`: what recording costs the control loop, with 1 + 3 arms at 500 Hz.

The product's path: `replica serve` on the MuJoCo twin of a 4-arm cell (a primary and three
followers, identity maps; `--cell`-file of its own) with its controller process, a process of
this bench streaming primary targets at 100 Hz over the WebSocket, engaged. Phases alternate,
`--rounds` times: `off` (no recording) then `on` (an episode started and stopped through
`POST /api/v1/recordings`: the server's recorder subscribes to the controller's every tick),
each `--seconds` long; the `off` phases are the baseline measured in the same run. Per phase:
the controller's ticks, deadline misses (% of ticks) and tick rate (from its decimated state
key, read as a bare Zenoh subscriber); per recording: frames, dropped (the recorder's queue or
gaps in the ticks it got), MCAP bytes per second, the writer process's CPU share. Then the
LeRobot export time of the last episode for one follower (data only; `--export-videos` also
renders and encodes the video, which costs far more than the data).

`--in-process`: the loop and the recorder's writer in this process instead (no server): the
layout before the controller process, kept as a comparison.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json

DOWN_WXYZ = np.array([0.0, 1.0, 0.0, 0.0])
CENTRE_M = np.array([0.6, 0.3, 1.15])


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--seconds", type=float, default=600.0, help="length of each phase [s] (default 600)")
    add("--rounds", type=int, default=1, help="off/on pairs (default 1)")
    add("--followers", type=int, default=3, help="follower arms besides the primary (default 3)")
    add("--rate-hz", type=float, default=500.0, help="loop rate [Hz] (default 500)")
    add("--warmup", type=float, default=3.0, help="settling time before each phase [s]")
    add("--export-videos", action="store_true", help="time the export with its video too")
    add("--in-process", action="store_true", help="the loop in this process, no server")
    add_output_arguments(parser)


def bench_cell(followers: int) -> Any:
    from sim.config import CellConfig, arm_at

    arms = [arm_at("primary", "primary", (0.0, 0.0, 0.0))]
    arms += [
        arm_at(f"follower_{i}", "follower", (0.0, 0.6 * i, 0.0)) for i in range(1, followers + 1)
    ]
    return CellConfig(arms=tuple(arms))


class _Driver:
    """Primary targets on a slow circle at 100 Hz, from a thread (like a REST client)."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-driver", daemon=True)

    def __enter__(self) -> _Driver:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            t = time.monotonic() - t0
            p = CENTRE_M + 0.05 * np.array([math.cos(0.5 * t), math.sin(0.5 * t), 0.0])
            self.loop.set_primary_target(p, DOWN_WXYZ, source="bench")
            self._stop.wait(0.01)


def _phase(loop: Any, seconds: float) -> dict[str, Any]:
    a = loop.snapshot()
    time.sleep(seconds)
    b = loop.snapshot()
    ticks = b.seq - a.seq
    misses = b.deadline_misses - a.deadline_misses
    return {
        "ticks": ticks,
        "misses": misses,
        "miss_pct": 100.0 * misses / max(ticks, 1),
        "ticks_per_s": ticks / max(b.stamp_s - a.stamp_s, 1e-9),
        "fault": b.fault,
    }


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or args.rounds < 1 or not 0 <= args.followers <= 15:
        raise SystemExit("bench record: --seconds > 0, --rounds >= 1, --followers in 0..15")
    rows, last, follower, arms = _served(args) if not args.in_process else _in_process(args)
    from server.recording.lerobot import export_lerobot

    with tempfile.TemporaryDirectory(prefix="replica-bench-export-") as tmp:
        t0 = time.perf_counter()
        exported = export_lerobot(
            [last], follower, Path(tmp) / "lerobot", fps=30, videos=args.export_videos
        )
        export_s = time.perf_counter() - t0
    last.unlink(missing_ok=True)
    return _report(args, rows, arms, follower, exported.total_frames, export_s)


def _served(args: argparse.Namespace) -> tuple[list[dict[str, Any]], Path, str, int]:
    """serve + its controller process; the episodes through REST."""
    import multiprocessing

    import httpx
    import psutil

    from server.bench.load import AUTH, Serve, Watch, _gen_ws, cell_arm, cell_toml
    from server.runtime import free_port

    names = ["primary"] + [f"follower_{i}" for i in range(1, args.followers + 1)]
    table = {"name": "record", "arms": [cell_arm("primary", "primary", (0.0, 0.0, 0.0))]}
    table["arms"] += [cell_arm(n, "follower", (0.0, 0.6 * i, 0.0)) for i, n in enumerate(names)][1:]
    tmp = Path(tempfile.mkdtemp(prefix="replica-bench-record-"))
    (tmp / "cell.toml").write_text(cell_toml(table))
    link = f"tcp/127.0.0.1:{free_port()}"
    extra = ("--cell", str(tmp / "cell.toml"))
    srv = Serve(tmp / "data", link, in_process=False, ui=False, extra=extra)
    watch = Watch(link)
    ctx = multiprocessing.get_context("spawn")
    stop, out = ctx.Event(), ctx.Queue()
    gen = ctx.Process(target=_gen_ws, args=(srv.url, 100.0, stop, out))
    rows: list[dict[str, Any]] = []
    last = tmp / "last.mcap"
    try:
        c = httpx.Client(base_url=srv.url, headers=AUTH, timeout=60)
        deadline = time.monotonic() + 30.0
        while not watch.latest and time.monotonic() < deadline:
            time.sleep(0.05)
        if not watch.latest:
            raise SystemExit("bench record: no state from the controller within 30 s")
        gen.start()
        time.sleep(1.0)
        for _ in range(10):
            # A controller still building its model may have gone quiet for a moment: the
            # latched CONTROLLER_LOST needs the reset an operator would do.
            c.post("/api/v1/teleop/reset")
            r = c.post("/api/v1/teleop/engage")
            if r.status_code == 200:
                break
            time.sleep(0.5)
        else:
            raise SystemExit(f"bench record: engage refused: {r.text}")

        def writer_cpu_s() -> float:
            total = 0.0
            for kid in psutil.Process(srv.proc.pid).children(recursive=True):
                with contextlib.suppress(psutil.Error):
                    if "writer_proc" in " ".join(kid.cmdline()):
                        t = kid.cpu_times()
                        total += t.user + t.system
            return total

        for rnd in range(args.rounds):
            time.sleep(args.warmup)
            rows.append({"round": rnd, "recording": "off", **_watched(watch, args.seconds)})
            _say(rows[-1])
            time.sleep(args.warmup)
            r = c.post("/api/v1/recordings", json={"name": f"bench-{rnd}", "task": "bench"})
            if r.status_code != 201:
                raise SystemExit(f"bench record: start refused: {r.status_code} {r.text}")
            rec_id = r.json()["id"]
            cpu0 = writer_cpu_s()
            row = {"round": rnd, "recording": "on", **_watched(watch, args.seconds)}
            cpu = writer_cpu_s() - cpu0
            stats = c.post(f"/api/v1/recordings/{rec_id}/stop").json()
            row.update(
                frames=stats["frames"],
                dropped=stats["dropped"],
                mcap_bytes=stats["bytes"],
                mcap_bytes_per_s=stats["bytes"] / max(stats["duration_s"], 1e-9),
                writer_error=stats["error"],
                writer_cpu_share=cpu / args.seconds,
            )
            rows.append(row)
            _say(row)
            if rnd == args.rounds - 1:
                with (
                    c.stream("GET", f"/api/v1/recordings/{rec_id}/mcap") as resp,
                    last.open("wb") as f,
                ):
                    for chunk in resp.iter_bytes():
                        f.write(chunk)
    finally:
        stop.set()
        gen.join(10)
        if gen.is_alive():
            gen.kill()
        watch.close()
        srv.stop()
    return rows, last, names[1] if len(names) > 1 else names[0], len(names)


def _watched(watch: Any, seconds: float) -> dict[str, Any]:
    """The controller's ticks and misses over `seconds`, from its decimated state."""
    a = dict(next(iter(watch.latest.values())))
    time.sleep(seconds)
    b = dict(next(iter(watch.latest.values())))
    ticks = b["seq"] - a["seq"]
    misses = b["deadline_misses"] - a["deadline_misses"]
    return {
        "ticks": ticks,
        "misses": misses,
        "miss_pct": 100.0 * misses / max(ticks, 1),
        "ticks_per_s": ticks / max(b["wall_s"] - a["wall_s"], 1e-9),
        "tick_p99_ms": b.get("tick_p99_ms"),
        "states_dropped": b.get("states_dropped", 0) - a.get("states_dropped", 0),
        "fault": b["fault"],
    }


def _say(row: dict[str, Any]) -> None:
    text = f"bench record: round {row['round']} {row['recording']}: {row['miss_pct']:.3f} % missed"
    if row["recording"] == "on":
        text += (
            f", {row['dropped']} dropped, {row['mcap_bytes_per_s'] / 1e3:.0f} kB/s, "
            f"writer {row['writer_cpu_share']:.2f} of a core"
        )
    print(text, flush=True)


def _in_process(args: argparse.Namespace) -> tuple[list[dict[str, Any]], Path, str, int]:
    """The loop and the writer in this process (the layout before the controller process)."""
    from server.recording import LoopSource, cell_to_dict
    from server.recording.writer import EpisodeWriter, spawn_writer
    from sim import ControlLoop, LoopConfig
    from sim.capture.twin import ensure_gl_backend
    from sim.mujoco_backend import MujocoBackend

    ensure_gl_backend()
    cell = bench_cell(args.followers)
    backend = MujocoBackend(cell)
    loop = ControlLoop(cell, backend, LoopConfig(rate_hz=args.rate_hz))
    rows: list[dict[str, Any]] = []
    tmp = Path(tempfile.mkdtemp(prefix="replica-bench-record-"))
    last = tmp / "last.mcap"
    loop.start()
    try:
        loop.set_primary_target(CENTRE_M, DOWN_WXYZ, source="bench")
        loop.engage()
        with _Driver(loop):
            for rnd in range(args.rounds):
                time.sleep(args.warmup)
                rows.append({"round": rnd, "recording": "off", **_phase(loop, args.seconds)})
                _say(rows[-1])
                spare = spawn_writer()
                time.sleep(args.warmup)
                last.unlink(missing_ok=True)
                writer = EpisodeWriter(
                    last,
                    LoopSource(loop),
                    cell.names,
                    metadata={"name": f"bench-{rnd}", "task": "bench"},
                    attachments={"cell.json": cell_to_dict(cell)},
                    process=spare,
                ).start()
                cpu0 = writer.process_cpu_s()
                row = {"round": rnd, "recording": "on", **_phase(loop, args.seconds)}
                writer_cpu_s = writer.process_cpu_s() - cpu0
                stats = writer.stop()
                row.update(
                    frames=stats.frames,
                    dropped=stats.dropped,
                    mcap_bytes=stats.bytes,
                    mcap_bytes_per_s=stats.bytes / max(stats.duration_s, 1e-9),
                    writer_error=stats.error,
                    # the writer process's CPU per second of recording (1.0: one core)
                    writer_cpu_share=writer_cpu_s / args.seconds,
                )
                rows.append(row)
                _say(row)
    finally:
        loop.stop()
        backend.close()
    follower = cell.followers[0].name if cell.followers else cell.primary.name
    return rows, last, follower, len(cell.arms)


def _report(
    args: argparse.Namespace,
    rows: list[dict[str, Any]],
    arms: int,
    follower: str,
    export_frames: int,
    export_s: float,
) -> int:
    off = [r for r in rows if r["recording"] == "off"]
    on = [r for r in rows if r["recording"] == "on"]

    def pct(rs: list[dict[str, Any]]) -> float:
        return 100.0 * sum(r["misses"] for r in rs) / max(sum(r["ticks"] for r in rs), 1)

    summary = {
        "mode": "in-process" if args.in_process else "serve + controller process",
        "arms": arms,
        "rate_hz": args.rate_hz,
        "seconds_per_phase": args.seconds,
        "rounds": args.rounds,
        "miss_pct_off": pct(off),
        "miss_pct_on": pct(on),
        "miss_pct_delta": pct(on) - pct(off),
        "dropped": sum(r["dropped"] for r in on),
        "mcap_bytes_per_s": float(np.mean([r["mcap_bytes_per_s"] for r in on])),
        "writer_cpu_share": float(np.mean([r["writer_cpu_share"] for r in on])),
        "export_s": export_s,
        "export_frames": export_frames,
        "export_videos": bool(args.export_videos),
    }
    headers = ["round", "recording", "ticks", "ticks/s", "missed %", "dropped", "MCAP kB/s"]
    table = [
        [
            r["round"],
            r["recording"],
            r["ticks"],
            r["ticks_per_s"],
            r["miss_pct"],
            r.get("dropped"),
            None if "mcap_bytes_per_s" not in r else r["mcap_bytes_per_s"] / 1e3,
        ]
        for r in rows
    ]
    title = f"bench record: 1 + {args.followers} arms, {summary['mode']}"
    print(format_table(headers, table, title=title))
    print(
        f"missed: {summary['miss_pct_off']:.3f} % off, {summary['miss_pct_on']:.3f} % on "
        f"(delta {summary['miss_pct_delta']:+.3f} pp); dropped {summary['dropped']}; "
        f"export of {export_frames} frames at 30 fps for {follower}: {export_s:.1f} s"
        f"{' (with video)' if args.export_videos else ' (data only)'}"
    )
    write_json(args.json, "record", {"summary": summary, "phases": rows})
    return 0
