"""`replica bench record`: what recording costs the control loop, with 1 + 3 arms at 500 Hz.

One process, the real loop on the MuJoCo twin of a 4-arm cell (a primary and three
followers, identity maps), a thread streaming primary targets at 100 Hz like a REST client,
engaged. Phases alternate, `--rounds` times: `off` (no recording) then `on` (an episode
recorded through the same EpisodeWriter the server uses), each `--seconds` long; the `off`
phases are the baseline measured in the same run. Per phase: ticks, deadline misses (% of
ticks), the loop's tick rate; per recording: frames, dropped, MCAP bytes per second. Then
the LeRobot export time of the last episode for one follower (data only; `--export-videos`
also renders and encodes the video, which costs far more than the data).
"""

from __future__ import annotations

import argparse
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
    from server.recording import LoopSource, cell_to_dict
    from server.recording.lerobot import export_lerobot
    from server.recording.writer import EpisodeWriter, spawn_writer
    from sim import ControlLoop, LoopConfig
    from sim.capture.twin import ensure_gl_backend
    from sim.mujoco_backend import MujocoBackend

    ensure_gl_backend()
    if args.seconds <= 0 or args.rounds < 1 or args.followers < 0:
        raise SystemExit("bench record: --seconds > 0, --rounds >= 1, --followers >= 0")
    cell = bench_cell(args.followers)
    backend = MujocoBackend(cell)
    loop = ControlLoop(cell, backend, LoopConfig(rate_hz=args.rate_hz))
    rows: list[dict[str, Any]] = []
    last: Path | None = None
    with tempfile.TemporaryDirectory(prefix="replica-bench-record-") as tmp:
        loop.start()
        try:
            loop.set_primary_target(CENTRE_M, DOWN_WXYZ, source="bench")
            loop.engage()
            with _Driver(loop):
                for r in range(args.rounds):
                    time.sleep(args.warmup)
                    rows.append({"round": r, "recording": "off", **_phase(loop, args.seconds)})
                    print(
                        f"bench record: round {r} off: {rows[-1]['miss_pct']:.3f} % missed",
                        flush=True,
                    )
                    spare = spawn_writer()
                    time.sleep(args.warmup)
                    path = Path(tmp) / f"episode-{r}.mcap"
                    writer = EpisodeWriter(
                        path,
                        LoopSource(loop),
                        cell.names,
                        metadata={"name": f"bench-{r}", "task": "bench"},
                        attachments={"cell.json": cell_to_dict(cell)},
                        process=spare,
                    ).start()
                    cpu0 = writer.process_cpu_s()
                    row = {"round": r, "recording": "on", **_phase(loop, args.seconds)}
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
                    last = path
                    print(
                        f"bench record: round {r} on: {row['miss_pct']:.3f} % missed, "
                        f"{stats.dropped} dropped, {row['mcap_bytes_per_s'] / 1e3:.0f} kB/s, "
                        f"writer {row['writer_cpu_share']:.2f} of a core",
                        flush=True,
                    )
        finally:
            loop.stop()
            backend.close()
        assert last is not None
        follower = cell.followers[0].name if cell.followers else cell.primary.name
        t0 = time.perf_counter()
        exported = export_lerobot(
            [last], follower, Path(tmp) / "lerobot", fps=30, videos=args.export_videos
        )
        export_s = time.perf_counter() - t0

    off = [r for r in rows if r["recording"] == "off"]
    on = [r for r in rows if r["recording"] == "on"]

    def pct(rs: list[dict[str, Any]]) -> float:
        return 100.0 * sum(r["misses"] for r in rs) / max(sum(r["ticks"] for r in rs), 1)

    summary = {
        "arms": len(cell.arms),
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
        "export_frames": exported.total_frames,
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
    print(format_table(headers, table, title=f"bench record: 1 + {args.followers} arms"))
    print(
        f"missed: {summary['miss_pct_off']:.3f} % off, {summary['miss_pct_on']:.3f} % on "
        f"(delta {summary['miss_pct_delta']:+.3f} pp); dropped {summary['dropped']}; "
        f"export of {exported.total_frames} frames at 30 fps for {follower}: {export_s:.1f} s"
        f"{' (with video)' if args.export_videos else ' (data only)'}"
    )
    write_json(args.json, "record", {"summary": summary, "phases": rows})
    return 0
