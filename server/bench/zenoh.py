"""`replica bench zenoh`: command-to-state round trip over Zenoh against `replica robot-sim`.

Starts `replica robot-sim` in another process on a free loopback port, drives every arm with a
`ZenohBackend` at `--rate-hz` for `--duration` seconds and measures, per command, the time from
publishing it to receiving the first joint state that reports it applied. Also counts lost
messages (commands the robot side never saw, gaps in the state stream) and the CPU used by
each process. Targets on loopback: p99 <= 2 ms, nothing lost over 60 s.

`--via-bridge` then measures the same through zenoh-bridge-ros2dds and DDS, in the same run:
the bridge (a router on a free loopback port, the one config of docker/compose.yaml) and the
DDS driver of `interop.dds_driver` instead of robot-sim. The bridge drops Zenoh attachments, so
the round trip is matched from both ends instead: the driver records each command it decoded
(its values, and the header stamp of the first joint state that reported it applied), the bench
records when it sent each command and when each stamped state arrived. Target: p99 <= 3 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json
from server.child_process import ChildProcess

TARGET_P99_MS = 2.0
TARGET_BRIDGE_P99_MS = 3.0


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    add("--warmup", type=float, default=1.0, help="unmeasured seconds first (default 1)")
    add("--rate-hz", type=float, default=500.0, help="command rate per arm [Hz] (default 500)")
    add("--cell", type=Path, default=None, metavar="FILE", help="cell file (default: the paper's)")
    add("--robots", default=None, help="comma-separated arms (default: every arm of the cell)")
    add("--fixed-rate", action="store_true", help="robot-sim ticks on its clock only")
    add(
        "--via-bridge",
        action="store_true",
        help="also through zenoh-bridge-ros2dds and DDS (needs `bash scripts/interop.sh` once)",
    )
    add_output_arguments(parser)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def robot_sim_process(
    endpoint: str,
    robots: str,
    *,
    extra: tuple[str, ...] = (),
    ready_timeout_s: float = 60.0,
    cell: Path | None = None,
) -> Iterator[ChildProcess]:
    """`replica robot-sim` listening on `endpoint`, ready when yielded; always stopped (and
    gone with the bench if the bench is killed)."""
    cmd = [sys.executable, "-m", "server.cli", "robot-sim", "--robots", robots]
    if cell is not None:
        cmd += ["--cell", str(cell)]
    cmd += ["--zenoh-listen", endpoint, *extra]
    child = ChildProcess(cmd, "robot-sim: ready", name="robot-sim")
    try:
        yield child.wait_ready(ready_timeout_s)
    finally:
        child.stop(5.0)


def _cpu_s(proc: Any) -> float:
    t = proc.cpu_times()
    return float(t.user + t.system)


def measure(
    endpoint: str,
    robots: tuple[str, ...],
    *,
    duration_s: float,
    warmup_s: float,
    rate_hz: float,
    sim_pid: int,
    cell: Any = None,
) -> dict[str, Any]:
    """Drive `robots` over Zenoh against the robot-sim at `endpoint`; the bench's results."""
    import psutil

    from server.errors import ServerError
    from sim.robot_sim import STATS_TOPIC, query_stats
    from sim.zenoh_backend import ZenohBackend
    from sim.zenoh_session import ZenohConfig, ros_key

    config = ZenohConfig(connect=(endpoint,))
    backend = ZenohBackend(robots, config if cell is None else config.for_cell(cell))
    try:
        if not backend.wait_for_states(10.0):
            raise ServerError(f"bench zenoh: no joint states from robot-sim at {endpoint}")
        me, sim = psutil.Process(), psutil.Process(sim_pid)

        def drive(seconds: float) -> tuple[int, float]:
            return _drive(backend, robots, seconds, rate_hz)

        drive(warmup_s)
        for robot in robots:
            backend.take_round_trips_s(robot)
        before = backend.health()
        cpu0_me, cpu0_sim, wall0 = _cpu_s(me), _cpu_s(sim), time.monotonic()
        ticks, elapsed = drive(duration_s)
        time.sleep(0.05)  # the last commands' states are in flight
        wall = time.monotonic() - wall0
        cpu_me, cpu_sim = _cpu_s(me) - cpu0_me, _cpu_s(sim) - cpu0_sim
        after = backend.health()
        rts = {r: backend.take_round_trips_s(r) for r in robots}
        stats = query_stats(backend.session, ros_key(STATS_TOPIC))
    finally:
        backend.close()
    # Commands the loop asked for, including those a fault kept from the wire.
    sent = sum(
        a.commands_sent + a.commands_suppressed - b.commands_sent - b.commands_suppressed
        for a, b in zip(after.robots, before.robots, strict=True)
    )
    states_lost = sum(
        a.states_lost - b.states_lost for a, b in zip(after.robots, before.robots, strict=True)
    )
    suppressed = sum(
        a.commands_suppressed - b.commands_suppressed
        for a, b in zip(after.robots, before.robots, strict=True)
    )
    received = sum(int(stats["robots"][r]["commands_received"]) for r in robots)
    # Every command ever sent (warm-up included) against every command robot-sim received.
    commands_lost = sum(a.commands_sent for a in after.robots) - received
    all_rt = np.concatenate([rts[r] for r in robots]) * 1e3
    per_arm = {
        r: {
            "round_trip_ms_p50": _pct(rts[r] * 1e3, 50),
            "round_trip_ms_p99": _pct(rts[r] * 1e3, 99),
            "round_trips": len(rts[r]),
            "states_received": a.states_received - b.states_received,
        }
        for r, a, b in zip(robots, after.robots, before.robots, strict=True)
    }
    return {
        "arms": len(robots),
        "robots": list(robots),
        "duration_s": elapsed,
        "rate_hz": ticks / elapsed if elapsed > 0 else 0.0,
        "rate_hz_requested": rate_hz,
        "messages_sent": sent,
        "messages_lost": int(max(commands_lost, 0) + states_lost),
        "commands_lost": int(max(commands_lost, 0)),
        "states_lost": int(states_lost),
        "commands_suppressed_by_faults": int(suppressed),
        "round_trips": len(all_rt),
        "commands_without_round_trip": int(sent - len(all_rt)),
        "round_trip_ms_p50": _pct(all_rt, 50),
        "round_trip_ms_p90": _pct(all_rt, 90),
        "round_trip_ms_p99": _pct(all_rt, 99),
        "round_trip_ms_max": float(all_rt.max()) if len(all_rt) else float("nan"),
        "cpu_percent_bench": 100.0 * cpu_me / wall,
        "cpu_percent_robot_sim": 100.0 * cpu_sim / wall,
        "robot_sim_ticks": int(stats["ticks"]),
        "per_arm": per_arm,
        "target_round_trip_ms_p99": TARGET_P99_MS,
        "meets_target": bool(
            len(all_rt)
            and _pct(all_rt, 99) <= TARGET_P99_MS
            and commands_lost + states_lost + suppressed == 0
        ),
    }


def measure_via_bridge(
    endpoint: str,
    robots: tuple[str, ...],
    *,
    duration_s: float,
    warmup_s: float,
    rate_hz: float,
    driver: Any,
    bridge_pid: int,
    record: Path,
) -> dict[str, Any]:
    """Drive `robots` through the bridge at `endpoint` to the DDS `driver` (a started
    `server.bench.ros2_bridge.Child` writing `record` when stopped); the bench's results."""
    import psutil

    from server.errors import ServerError
    from sim.cdr import CdrError, decode_joint_state
    from sim.zenoh_backend import ZenohBackend
    from sim.zenoh_session import STATE_TOPIC, ZenohConfig

    backend = ZenohBackend(robots, ZenohConfig(connect=(endpoint,)))
    arrivals: dict[str, dict[float, float]] = {r: {} for r in robots}

    def on_state(robot: str, sample: Any) -> None:
        now = time.monotonic()
        with contextlib.suppress(CdrError):  # the backend counts malformed states
            arrivals[robot].setdefault(decode_joint_state(sample.payload.to_bytes()).stamp_s, now)

    subs = [
        backend.session.declare_subscriber(
            backend.config.key(r, STATE_TOPIC), lambda s, r=r: on_state(r, s)
        )
        for r in robots
    ]
    log: list[tuple[str, float, tuple[float, ...]]] = []
    try:
        # DDS discovery through the bridge takes a few seconds on a fresh start.
        if not backend.wait_for_states(30.0):
            raise ServerError(f"bench zenoh: no joint states through the bridge at {endpoint}")
        me = psutil.Process()
        procs = {"bridge": psutil.Process(bridge_pid), "driver": psutil.Process(driver.proc.pid)}
        _drive(backend, robots, warmup_s, rate_hz, log)
        first_measured = len(log)
        before = backend.health()
        cpu0 = {"bench": _cpu_s(me), **{k: _cpu_s(p) for k, p in procs.items()}}
        wall0 = time.monotonic()
        ticks, elapsed = _drive(backend, robots, duration_s, rate_hz, log)
        time.sleep(0.05)  # the last commands' states are in flight
        wall = time.monotonic() - wall0
        cpu = {"bench": _cpu_s(me), **{k: _cpu_s(p) for k, p in procs.items()}}
        after = backend.health()
    finally:
        for sub in subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        backend.close()
    driver.stop()
    if not record.is_file():
        raise ServerError(f"bench zenoh: the DDS driver wrote no record: {''.join(driver.lines)}")
    decoded = json.loads(record.read_text())
    rt, counts = _match_round_trips(log, first_measured, decoded["commands"], arrivals)
    suppressed = sum(
        a.commands_suppressed - b.commands_suppressed
        for a, b in zip(after.robots, before.robots, strict=True)
    )
    suppressed_all = sum(a.commands_suppressed for a in after.robots)
    # Every command put on the wire (warm-up included) that the driver never decoded.
    commands_lost = max(len(log) - suppressed_all - counts["matched"], 0)
    rt_ms = np.array(rt) * 1e3
    res = {
        "path": "zenoh -> zenoh-bridge-ros2dds -> DDS -> interop.dds_driver",
        "arms": len(robots),
        "robots": list(robots),
        "duration_s": elapsed,
        "rate_hz": ticks / elapsed if elapsed > 0 else 0.0,
        "rate_hz_requested": rate_hz,
        "messages_sent": len(log) - first_measured,
        "messages_lost": int(commands_lost + counts["states_lost"]),
        "commands_lost": int(commands_lost),
        "commands_decoded_not_sent": counts["unmatched"],
        "states_lost": counts["states_lost"],
        "commands_suppressed_by_faults": int(suppressed),
        "round_trips": len(rt_ms),
        "round_trip_ms_p50": _pct(rt_ms, 50),
        "round_trip_ms_p90": _pct(rt_ms, 90),
        "round_trip_ms_p99": _pct(rt_ms, 99),
        "round_trip_ms_max": float(rt_ms.max()) if len(rt_ms) else float("nan"),
        **{f"cpu_percent_{k}": 100.0 * (cpu[k] - cpu0[k]) / wall for k in cpu},
        "driver_ticks": int(decoded["ticks"]),
        "target_round_trip_ms_p99": TARGET_BRIDGE_P99_MS,
    }
    res["meets_target"] = bool(
        len(rt_ms)
        and res["round_trip_ms_p99"] <= TARGET_BRIDGE_P99_MS
        and res["messages_lost"] + suppressed == 0
    )
    return res


def _match_round_trips(
    log: list[tuple[str, float, tuple[float, ...]]],
    first_measured: int,
    decoded: list[dict[str, Any]],
    arrivals: dict[str, dict[float, float]],
) -> tuple[list[float], dict[str, int]]:
    """Pair the commands sent (`log`) with those the driver decoded, by exact values in
    order (so a lost command shows as a value never decoded), and each applied one with the
    arrival of its state. Round trips [s] of the measured commands, and the counts."""
    from collections import deque

    queues: dict[tuple[str, tuple[float, ...]], deque[int]] = {}
    for i, (robot, _, values) in enumerate(log):
        queues.setdefault((robot, values), deque()).append(i)
    rt: list[float] = []
    counts = {"matched": 0, "unmatched": 0, "states_lost": 0}
    for cmd in decoded:
        queue = queues.get((cmd["robot"], tuple(cmd["data"])))
        if not queue:
            counts["unmatched"] += 1  # e.g. the zero command sent on close
            continue
        i = queue.popleft()
        counts["matched"] += 1
        stamp = cmd["applied_stamp"]
        if i < first_measured or stamp is None:  # warm-up, or superseded before a tick
            continue
        # The same float as sim.cdr.decode_joint_state computes from the header.
        arrived = arrivals[cmd["robot"]].get(float(stamp[0]) + float(stamp[1]) * 1e-9)
        if arrived is None:
            counts["states_lost"] += 1
            continue
        rt.append(arrived - log[i][1])
    return rt, counts


def _drive(
    backend: Any,
    robots: tuple[str, ...],
    seconds: float,
    rate_hz: float,
    log: list[tuple[str, float, tuple[float, ...]]] | None = None,
) -> tuple[int, float]:
    """Command every arm at rate_hz for seconds; (commands per arm, elapsed s). With `log`,
    each command's (robot, monotonic send time, values) is appended to it."""
    period = 1.0 / rate_hz
    phase = np.random.default_rng(0).uniform(0, 2 * np.pi, size=6)
    t0 = time.monotonic()
    k = 0
    while True:
        deadline = t0 + k * period
        now = time.monotonic()
        if deadline - t0 >= seconds:
            time.sleep(max(0.0, t0 + seconds - now))
            return k, time.monotonic() - t0
        if deadline > now:
            time.sleep(deadline - now)
        # Slow sinusoidal joint speeds: the arms move a little and stay in range.
        v = 0.05 * np.sin(2 * np.pi * 0.5 * k * period + phase)
        for robot in robots:
            if log is not None:
                log.append((robot, time.monotonic(), tuple(v.tolist())))
            backend.send_joint_velocities(robot, v)
        k += 1


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(args: argparse.Namespace) -> int:
    from server.errors import SettingsError

    if not args.duration > 0 or not args.rate_hz > 0 or args.warmup < 0:
        raise SettingsError("--duration and --rate-hz must be > 0, --warmup >= 0")
    from sim.cell_file import load_cell

    cell = load_cell(args.cell)
    if args.robots is None:
        robots = cell.names
    else:
        robots = tuple(r.strip() for r in args.robots.split(",") if r.strip())
    if args.via_bridge:
        from server.bench.ros2_bridge import bridge_binary

        bridge_binary()  # fails now, with how to build it, rather than after the direct run
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    extra = ("--fixed-rate",) if args.fixed_rate else ()
    with robot_sim_process(endpoint, ",".join(robots), extra=extra, cell=args.cell) as proc:
        res = measure(
            endpoint,
            robots,
            duration_s=args.duration,
            warmup_s=args.warmup,
            rate_hz=args.rate_hz,
            sim_pid=proc.proc.pid,
            cell=cell,
        )
    res["robot_sim_tick"] = "fixed" if args.fixed_rate else "on-command"
    rows = [
        [r, v["round_trips"], v["round_trip_ms_p50"], v["round_trip_ms_p99"]]
        for r, v in res["per_arm"].items()
    ]
    rows.append(["all", res["round_trips"], res["round_trip_ms_p50"], res["round_trip_ms_p99"]])
    print(
        format_table(
            ["arm", "round trips", "p50 ms", "p99 ms"],
            rows,
            title=f"zenoh round trip, {res['arms']} arms at {res['rate_hz']:.1f} Hz "
            f"for {res['duration_s']:.1f} s (target p99 <= {TARGET_P99_MS} ms)",
        )
    )
    print(
        format_table(
            ["sent", "lost", "cmd lost", "states lost", "suppressed", "cpu bench %", "cpu sim %"],
            [
                [
                    res["messages_sent"],
                    res["messages_lost"],
                    res["commands_lost"],
                    res["states_lost"],
                    res["commands_suppressed_by_faults"],
                    res["cpu_percent_bench"],
                    res["cpu_percent_robot_sim"],
                ]
            ],
        )
    )
    if args.via_bridge:
        res["via_bridge"] = _run_via_bridge(args, robots)
        _print_comparison(res)
    write_json(args.json, "zenoh", res)
    return 0


def _run_via_bridge(args: argparse.Namespace, robots: tuple[str, ...]) -> dict[str, Any]:
    import tempfile

    from server.bench.ros2_bridge import bridge_and_driver

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="replica-bench-") as tmp:
        record = Path(tmp) / "driver.json"
        with bridge_and_driver(endpoint, ",".join(robots), record=record) as (bridge, driver):
            return measure_via_bridge(
                endpoint,
                robots,
                duration_s=args.duration,
                warmup_s=args.warmup,
                rate_hz=args.rate_hz,
                driver=driver,
                bridge_pid=bridge.proc.pid,
                record=record,
            )


def _print_comparison(res: dict[str, Any]) -> None:
    bridge = res["via_bridge"]
    rows = [
        [
            name,
            *(r[k] for k in ("round_trips", "round_trip_ms_p50", "round_trip_ms_p99")),
            *(r[k] for k in ("round_trip_ms_max", "messages_lost")),
            r["commands_suppressed_by_faults"],
            target,
        ]
        for name, r, target in (
            ("zenoh -> robot-sim", res, TARGET_P99_MS),
            ("zenoh -> bridge -> DDS driver", bridge, TARGET_BRIDGE_P99_MS),
        )
    ]
    print(
        format_table(
            ["path", "round trips", "p50 ms", "p99 ms", "max ms", "lost", "suppressed", "target"],
            rows,
            title=f"command -> state round trip, same run, {bridge['arms']} arms at "
            f"{bridge['rate_hz']:.1f} Hz for {bridge['duration_s']:.1f} s each",
        )
    )
    print(
        format_table(
            ["cpu bench %", "cpu bridge %", "cpu driver %", "driver ticks"],
            [
                [
                    bridge["cpu_percent_bench"],
                    bridge["cpu_percent_bridge"],
                    bridge["cpu_percent_driver"],
                    bridge["driver_ticks"],
                ]
            ],
        )
    )
