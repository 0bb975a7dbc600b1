"""`replica bench replicate`: the paper's Experiment 1 replayed in the MuJoCo twin.

The primary (left arm) is driven through Target 1 -> 2 -> 3 -> 4 -> 1 -> 3 -> 2 -> 4 (red, blue,
green, yellow of the Experiment 1 table) with minimum-jerk moves and a dwell at each target;
the follower (right arm) replicates through the map fitted by each method (DIFF, R-DIFF,
TA-DIFF by default). Per method: settled follower error at each target, speeds, tracking error
while moving with and without the velocity feed-forward, and the loop's timing.

The run with feed-forward goes in real time on the loop's own thread (that is what the timing
numbers measure); the comparison run without feed-forward is stepped faster than real time.
After the runs, `machine_floor` measures in the same run what the machine's scheduling alone
costs: the deadline-miss rate of a thread that only busy-waits the loops' median tick time on
the same schedule.
`--fast` steps both (timing then shows compute only: no rate, no deadlines).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json

SEQUENCE = ("red", "blue", "green", "yellow", "red", "green", "blue", "yellow")
DEFAULT_METHODS = ("diff", "rdiff", "tadiff")
DOWN_WXYZ = np.array([0.0, 1.0, 0.0, 0.0])


def configure(parser: argparse.ArgumentParser) -> None:
    add_output_arguments(parser)
    parser.add_argument("--png", type=Path, default=None, help="write the figure (PNG) here")
    parser.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help="comma-separated mapping methods (default: diff,rdiff,tadiff)",
    )
    parser.add_argument("--move-s", type=float, default=4.0, help="duration of each move [s]")
    parser.add_argument("--dwell-s", type=float, default=2.0, help="dwell at each target [s]")
    parser.add_argument("--rate-hz", type=float, default=500.0, help="control loop rate [Hz]")
    parser.add_argument(
        "--targets",
        type=int,
        default=len(SEQUENCE),
        help=f"visit only the first N targets of the sequence (default {len(SEQUENCE)})",
    )
    parser.add_argument(
        "--fast", action="store_true", help="step every run faster than real time (no timing)"
    )
    parser.add_argument(
        "--cell",
        type=Path,
        default=None,
        metavar="FILE",
        help="cell file: the primary runs the sequence through its keypoints; every follower "
        "whose keypoints share the names gets a map (default: the paper's cell)",
    )
    parser.add_argument(
        "--followers",
        default=None,
        metavar="N,N,...",
        help="instead: for each N, a cell of the primary and N UR5e followers around a table, "
        "each at its own place and rotation with its own keypoints (e.g. 1,3,7,15); one "
        "method (the first of --methods), real time, with the machine floor per N",
    )
    parser.add_argument(
        "--floor-s",
        type=float,
        default=10.0,
        help="seconds of the machine-floor baseline after the runs (0: skip)",
    )


@dataclass(frozen=True)
class Trajectory:
    """Piecewise minimum-jerk path of the primary target through `points` (workspace frame)."""

    points: np.ndarray  # (M, 3): the start, then each target
    move_s: float
    dwell_s: float

    @property
    def duration_s(self) -> float:
        return (len(self.points) - 1) * (self.move_s + self.dwell_s)

    def at(self, t_s: float) -> tuple[np.ndarray, bool, int]:
        """(position (3,), moving, index of the segment) at time t_s."""
        seg_s = self.move_s + self.dwell_s
        i = int(min(max(t_s, 0.0) // seg_s, len(self.points) - 2))
        tau = (t_s - i * seg_s) / self.move_s
        if tau >= 1.0:
            return self.points[i + 1].copy(), False, i
        tau = max(tau, 0.0)
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        return self.points[i] + s * (self.points[i + 1] - self.points[i]), True, i

    def settle_times(self) -> list[float]:
        """End of each dwell (one per target) [s]."""
        seg_s = self.move_s + self.dwell_s
        return [(i + 1) * seg_s - 1e-6 for i in range(len(self.points) - 1)]


class _Record:
    """Per-tick samples in preallocated arrays (few objects: no GC pauses while recording).

    Columns: 0 trajectory time (wall clock in real time, the loop's clock when stepped),
    1 moving, 2-4 primary target, 5-7 primary tcp, 8 primary speed, 9 limited, 10 tick ms;
    then per follower k (in `followers` order) 6 columns from 11 + 7 k: its target, its tcp,
    and at 11 + 7 k + 6 its speed.
    """

    def __init__(self, capacity: int, followers: tuple[str, ...]) -> None:
        self.followers = followers
        self.data = np.full((capacity, 11 + 7 * len(followers)), np.nan)
        self.n = 0
        self.lost = 0  # ticks past the capacity: the run is then refused, never scored

    def add(self, s: Any, primary: str, moving: bool, t_s: float) -> None:
        if self.n >= len(self.data):
            self.lost += 1
            return
        p = s.robots[primary]
        row = self.data[self.n]
        row[0], row[1] = t_s, moving
        for col, value in ((2, p.target_position), (5, p.actual_position)):
            if value is not None:
                row[col : col + 3] = value
        row[8], row[9], row[10] = p.speed_mps, s.speed_scale < 1.0, s.last_tick_ms
        for k, name in enumerate(self.followers):
            f = s.robots[name]
            col = 11 + 7 * k
            if f.target_position is not None:
                row[col : col + 3] = f.target_position
            if f.actual_position is not None:
                row[col + 3 : col + 6] = f.actual_position
            row[col + 6] = f.speed_mps
        self.n += 1

    @property
    def rows(self) -> np.ndarray:
        return self.data[: self.n]

    @property
    def t(self) -> np.ndarray:
        return self.rows[:, 0]

    @property
    def moving(self) -> np.ndarray:
        return self.rows[:, 1] > 0.5

    def cmd(self, k: int = 0) -> np.ndarray:
        """Follower k's target (workspace frame)."""
        return self.rows[:, 11 + 7 * k : 14 + 7 * k]

    def act(self, k: int = 0) -> np.ndarray:
        """Follower k's tcp (workspace frame)."""
        return self.rows[:, 14 + 7 * k : 17 + 7 * k]

    def speed(self, k: int = 0) -> np.ndarray:
        return self.rows[:, 17 + 7 * k]

    @property
    def follower_cmd(self) -> np.ndarray:
        return self.cmd(0)

    @property
    def follower_act(self) -> np.ndarray:
        return self.act(0)

    @property
    def primary_speed(self) -> np.ndarray:
        return self.rows[:, 8]

    @property
    def follower_speed(self) -> np.ndarray:
        return self.speed(0)

    @property
    def limited(self) -> np.ndarray:
        return self.rows[:, 9] > 0.5

    @property
    def tick_ms(self) -> np.ndarray:
        return self.rows[:, 10]


# Followers stand on a grid around the primary (spacing leaves their reach spheres apart at
# home), each turned by its own yaw; their keypoints are Experiment 1's right-arm table,
# permuted and shifted per follower (seeded), so every follower gets its own map.
GRID_SPACING_M = 1.5
YAWS_DEG = (90.0, 180.0, 270.0, 45.0, 135.0, 225.0, 315.0, 0.0)


def followers_cell(n: int, seed: int = 0) -> Any:
    """A cell of the paper's primary and `n` UR5e followers (1 <= n <= 15), each at its own
    place and rotation with its own rearranged keypoints."""
    from sim.config import (
        BASE_IN_WORKSPACE_M,
        EXP1_LEFT,
        EXP1_RIGHT,
        ArmConfig,
        CellConfig,
        translation,
    )

    if not 1 <= n <= 15:
        raise ValueError(f"followers: must be 1..15, got {n}")
    rng = np.random.default_rng(seed)
    places = [(i, j) for i in range(-2, 3) for j in range(-2, 3) if (i, j) != (0, 0)]
    places.sort(key=lambda ij: (abs(ij[0]) + abs(ij[1]), ij))
    names = list(EXP1_RIGHT)
    base_pts = np.array([EXP1_RIGHT[k] for k in names])
    arms = [
        ArmConfig(
            name="primary",
            role="primary",
            T_world_base=translation(BASE_IN_WORKSPACE_M),
            T_world_workspace=np.eye(4),
            keypoints={k: np.array(v) for k, v in EXP1_LEFT.items()},
        )
    ]
    for k in range(n):
        i, j = places[k]
        yaw = np.deg2rad(YAWS_DEG[k % len(YAWS_DEG)])
        T_ws = translation((i * GRID_SPACING_M, j * GRID_SPACING_M, 0.0))
        c, s_ = np.cos(yaw), np.sin(yaw)
        T_ws[:2, :2] = [[c, -s_], [s_, c]]
        # Rotate the workspace about the point its arm stands at, so places stay on the grid.
        T_ws[:3, 3] -= T_ws[:3, :3] @ np.array(BASE_IN_WORKSPACE_M) - np.array(BASE_IN_WORKSPACE_M)
        pts = base_pts[rng.permutation(len(names))] + rng.uniform(-0.05, 0.05, (len(names), 3))
        arms.append(
            ArmConfig(
                name=f"follower_{k + 1}",
                role="follower",
                T_world_base=T_ws @ translation(BASE_IN_WORKSPACE_M),
                T_world_workspace=T_ws,
                keypoints=dict(zip(names, pts, strict=True)),
            )
        )
    return CellConfig(arms=tuple(arms), name=f"bench_1_plus_{n}")


def _trial(
    method: str,
    maps: dict[str, Any],
    *,
    realtime: bool,
    feedforward: bool,
    move_s: float,
    dwell_s: float,
    rate_hz: float,
    models: tuple[Any, Any],
    cell: Any,
    sequence: tuple[str, ...] = SEQUENCE,
    timers: dict[str, list[float]] | None = None,
) -> dict[str, Any]:
    """One run of the sequence on `cell`; maps: follower -> its map (followers without one
    hold still and are not scored)."""
    # Submodules, not the packages' __init__: see the note in `run`.
    from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M, HOME_TCP_M
    from sim.loop import ControlLoop
    from sim.loop_config import LoopConfig
    from sim.mujoco_backend import MujocoBackend

    primary = cell.primary
    followers = tuple(f.name for f in cell.followers if f.name in maps)
    box = primary.box_or(DEFAULT_BOX_LO_M, DEFAULT_BOX_HI_M)
    start_p = np.clip(np.array(HOME_TCP_M), box.lo_m, box.hi_m)
    traj_points = np.array([start_p] + [list(primary.keypoints[k]) for k in sequence])
    traj = Trajectory(traj_points, move_s, dwell_s)
    model, ik_model = models
    backend = MujocoBackend(cell, model)
    n_ticks = round((traj.duration_s + 0.2) * rate_hz)
    config = LoopConfig(rate_hz=rate_hz, feedforward=feedforward)
    loop = ControlLoop(cell, backend, config, ik_model=ik_model)
    for name in followers:
        loop.set_follower_map(name, maps[name], map_id=method, force=True)
    # Real time runs more ticks than planned: each streamed target wakes one (at most
    # 1 / wake_min_spacing times the rate, docs/control.md), and a late start adds some.
    spacing = config.wake_min_spacing or 1.0
    rec = _Record(round((n_ticks + 2 * rate_hz) / spacing) + 1000, followers)
    moving_flag = [False]

    clock: list[float | None] = [None]  # wall-clock start of a real-time run

    def listen(s: Any) -> None:
        if timers is not None:  # the loop's own part timings of the tick just run
            for part, value in loop.last_parts_s.items():
                timers.setdefault(part, []).append(value)
        t0 = clock[0]
        t_s = s.loop_time_s if t0 is None else time.perf_counter() - t0
        rec.add(s, primary.name, moving_flag[0], t_s)

    p0, _, _ = traj.at(0.0)
    loop.set_primary_target(p0, DOWN_WXYZ)
    loop.engage()
    loop.add_listener(listen)
    wall_s = 0.0
    try:
        if realtime:
            # Keep the collector from walking the setup's objects during the run.
            gc.collect()
            gc.freeze()
            start = time.perf_counter()
            clock[0] = start
            loop.start()
            # Stream targets at ~250 Hz by wall time, like an operator's device would.
            while True:
                t = time.perf_counter() - start
                if t > traj.duration_s + 0.1:
                    break
                p, moving, _ = traj.at(t)
                moving_flag[0] = moving
                loop.set_primary_target(p, DOWN_WXYZ)
                time.sleep(0.004)
            snap = loop.snapshot()
            loop.stop()
            wall_s = time.perf_counter() - start
            gc.unfreeze()
        else:
            for k in range(n_ticks):
                p, moving, _ = traj.at(k / rate_hz)
                moving_flag[0] = moving
                loop.set_primary_target(p, DOWN_WXYZ)
                snap = loop.run_ticks(1)
        warnings = backend.warnings()
    finally:
        loop.stop()
        backend.close()

    if rec.lost:
        from server.errors import ServerError

        raise ServerError(f"bench replicate: {rec.lost} ticks past the record's capacity")
    t = rec.t
    moving = rec.moving
    per_follower: dict[str, dict[str, Any]] = {}
    for k, name in enumerate(followers):
        f_cmd, f_act = rec.cmd(k), rec.act(k)
        keypoints = cell.arm(name).keypoints
        settled, settled_tracking = [], []
        for target, t_settle in zip(sequence, traj.settle_times(), strict=True):
            i = min(int(np.searchsorted(t, t_settle)), len(t) - 1)
            if target in keypoints:
                settled.append(float(np.linalg.norm(f_act[i] - keypoints[target]) * 1e3))
            settled_tracking.append(float(np.linalg.norm(f_act[i] - f_cmd[i]) * 1e3))
        track = np.linalg.norm(f_cmd - f_act, axis=1)
        per_follower[name] = {
            "settled_error_mm": settled,
            "settled_error_max_mm": max(settled) if settled else float("nan"),
            "settled_tracking_error_mm": settled_tracking,
            "follower_speed_max_mps": float(np.nan_to_num(rec.speed(k)).max()),
            "tracking_error_moving_mm": float(np.nanmean(track[moving]) * 1e3),
        }
    first = per_follower[followers[0]]
    p_speed = np.nan_to_num(rec.primary_speed)
    out: dict[str, Any] = {
        "followers": per_follower,
        "settled_error_mm": first["settled_error_mm"],
        "settled_tracking_error_mm": first["settled_tracking_error_mm"],
        "follower_speed_max_mps": first["follower_speed_max_mps"],
        "primary_speed_max_mps": float(p_speed.max()),
        "tracking_error_moving_mm": first["tracking_error_moving_mm"],
        "limited_fraction": float(np.mean(rec.limited)),
        "ticks": int(snap.seq),
        # Over the whole run (the snapshot's own percentiles cover the last 2000 ticks).
        "tick_p50_ms": float(np.percentile(rec.tick_ms[1:], 50)),
        "tick_p99_ms": float(np.percentile(rec.tick_ms[1:], 99)),
        "mujoco_warnings": warnings,
        "record": rec,
    }
    if realtime:
        out["loop_rate_hz"] = snap.seq / wall_s if wall_s > 0 else float("nan")
        out["deadline_misses"] = int(snap.deadline_misses)
        out["deadline_miss_rate"] = snap.deadline_misses / max(1, snap.seq)
    else:
        out["loop_rate_hz"] = None
        out["deadline_misses"] = None
        out["deadline_miss_rate"] = None
    return out


def machine_floor(work_s: float, rate_hz: float, duration_s: float) -> dict[str, Any]:
    """The deadline-miss rate of a thread that only busy-waits `work_s` per period on the loop's
    schedule (same priority, sleep and skip rules): what this machine's scheduling alone costs
    a loop whose ticks take that long, measured in the same run."""
    import threading

    from sim.loop import ControlLoop
    from sim.loop_config import LoopConfig

    nice = LoopConfig().thread_nice
    period = 1.0 / rate_hz
    out: dict[str, Any] = {}

    def run() -> None:
        if nice is not None:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        ControlLoop._tighten_timer_slack()
        next_t = time.perf_counter()
        end = next_t + duration_s
        ticks = misses = 0
        while next_t < end:
            next_t += period
            start = time.perf_counter()
            while time.perf_counter() - start < work_s:
                pass
            now = time.perf_counter()
            ticks += 1
            misses += now > next_t
            if now > next_t + period:
                next_t = now
                continue
            if next_t > now:
                time.sleep(next_t - now)
        out.update(ticks=ticks, deadline_misses=misses)

    thread = threading.Thread(target=run, name="replica-bench-floor")
    thread.start()
    thread.join()
    ticks = max(out.get("ticks", 0), 1)
    return {
        "work_ms": work_s * 1e3,
        "duration_s": duration_s,
        "ticks": out.get("ticks", 0),
        "deadline_misses": out.get("deadline_misses", 0),
        "deadline_miss_rate": out.get("deadline_misses", 0) / ticks,
    }


def _figure(path: Path, results: dict[str, dict[str, Any]], records: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(records)
    fig, axes = plt.subplots(2, len(methods), figsize=(5.2 * len(methods), 6.4), squeeze=False)
    colours = ("tab:red", "tab:green", "tab:blue")
    for j, method in enumerate(methods):
        rec = records[method]
        t = rec.t
        cmd, act = rec.follower_cmd, rec.follower_act
        ax = axes[0][j]
        for k, axis in enumerate("xyz"):
            ax.plot(t, cmd[:, k], "--", color=colours[k], lw=1.0, label=f"{axis} command")
            ax.plot(t, act[:, k], "-", color=colours[k], lw=1.4, alpha=0.8, label=f"{axis} actual")
        r = results[method]
        ax.set_title(
            f"{method.upper()}: follower position (settled max {r['settled_error_max_mm']:.1f} mm)"
        )
        ax.set_xlabel("time [s]")
        ax.set_ylabel("position [m] (follower workspace)")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7, ncol=3)
        ax = axes[1][j]
        ax.plot(t, rec.primary_speed, color="tab:gray", lw=1.2, label="primary")
        ax.plot(t, rec.follower_speed, color="tab:purple", lw=1.2, label="follower")
        ax.set_title(f"velocity norm (ratio {r['speed_ratio']:.2f})")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("|v| [m/s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Experiment 1 in the twin: Target 1-2-3-4-1-3-2-4")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    # Import submodules rather than the packages' __init__: an editable install made before
    # the packages had one resolves them as namespace packages outside the repository.
    from mapping.api import METHODS, fit
    from mapping.quality import quality as map_quality
    from server.errors import ServerError
    from sim.cell_file import load_cell
    from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M
    from sim.ik import build_ik_model
    from sim.scene import build_model

    methods = [m.strip() for m in str(args.methods).split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if not methods or unknown:
        raise ServerError(
            f"--methods: unknown {unknown or 'empty list'}; choose from {list(METHODS)}"
        )
    if not 1 <= args.targets <= len(SEQUENCE):
        raise ServerError(f"--targets: must be between 1 and {len(SEQUENCE)}")
    sequence = SEQUENCE[: args.targets]
    for name in ("move_s", "dwell_s", "rate_hz"):
        value = getattr(args, name)
        if not np.isfinite(value) or value <= 0:
            raise ServerError(f"--{name.replace('_', '-')}: must be a positive number")
    if not np.isfinite(args.floor_s) or not 0 <= args.floor_s <= 600:
        raise ServerError("--floor-s: must be a number of seconds in [0, 600]")
    if args.followers is not None:
        return _run_followers(args, methods[0], sequence)
    cell = load_cell(args.cell)
    names = tuple(k for k in SEQUENCE[:4] if k in cell.primary.keypoints)
    scored = [f for f in cell.followers if len(names) >= 4 and all(k in f.keypoints for k in names)]
    if not scored or any(k not in cell.primary.keypoints for k in sequence):
        raise ServerError(
            "--cell: the primary and at least one follower need the keypoints "
            f"{list(SEQUENCE[:4])} (the sequence visits them)"
        )
    models = (build_model(cell), build_ik_model(cell))
    src = cell.primary.keypoint_array(names)
    results: dict[str, dict[str, Any]] = {}
    records: dict[str, Any] = {}
    rows = []
    for method in methods:
        t0 = time.perf_counter()
        maps = {f.name: fit(method, src, f.keypoint_array(names)) for f in scored}
        fit_s = (time.perf_counter() - t0) / len(maps)
        m = maps[scored[0].name]
        box = cell.primary.box_or(DEFAULT_BOX_LO_M, DEFAULT_BOX_HI_M)
        quality = map_quality(m, box.lo_m, box.hi_m, spacing=0.02)
        common = dict(
            move_s=args.move_s,
            dwell_s=args.dwell_s,
            rate_hz=args.rate_hz,
            models=models,
            sequence=sequence,
            cell=cell,
        )
        with_ff = _trial(method, maps, realtime=not args.fast, feedforward=True, **common)
        no_ff = _trial(method, maps, realtime=False, feedforward=False, **common)
        records[method] = with_ff.pop("record")
        no_ff.pop("record")
        ratio = with_ff["follower_speed_max_mps"] / max(with_ff["primary_speed_max_mps"], 1e-9)
        res = {
            "settled_error_mm": with_ff["settled_error_mm"],
            "settled_error_max_mm": max(with_ff["settled_error_mm"]),
            "settled_tracking_error_mm": with_ff["settled_tracking_error_mm"],
            "follower_speed_max_mps": with_ff["follower_speed_max_mps"],
            "primary_speed_max_mps": with_ff["primary_speed_max_mps"],
            "speed_ratio": ratio,
            "tracking_error_moving_mm": with_ff["tracking_error_moving_mm"],
            "tracking_error_moving_mm_no_feedforward": no_ff["tracking_error_moving_mm"],
            "settled_error_mm_no_feedforward": no_ff["settled_error_mm"],
            "limited_fraction": with_ff["limited_fraction"],
            "loop_rate_hz": with_ff["loop_rate_hz"],
            "tick_p50_ms": with_ff["tick_p50_ms"],
            "tick_p99_ms": with_ff["tick_p99_ms"],
            "deadline_misses": with_ff["deadline_misses"],
            "deadline_miss_rate": with_ff["deadline_miss_rate"],
            "ticks": with_ff["ticks"],
            "mujoco_warnings": with_ff["mujoco_warnings"],
            "map_error_max_mm": m.report.error_max_m * 1e3,
            "map_max_gradient": quality.max_gradient,
            "map_min_det": quality.min_det,
            "fit_s": fit_s,
            "followers": {
                k: {"settled_error_mm": v["settled_error_mm"]}
                for k, v in with_ff["followers"].items()
            },
        }
        results[method] = res
        rows.append(
            [
                method,
                res["settled_error_max_mm"],
                res["map_error_max_mm"],
                res["map_max_gradient"],
                res["follower_speed_max_mps"],
                res["speed_ratio"],
                res["tracking_error_moving_mm"],
                res["tracking_error_moving_mm_no_feedforward"],
                res["loop_rate_hz"],
                res["tick_p99_ms"],
                res["deadline_miss_rate"],
            ]
        )
    headers = [
        "method",
        "settled max mm",
        "map err mm",
        "max grad",
        "follower v max",
        "v ratio",
        "track mm (ff)",
        "track mm (no ff)",
        "rate Hz",
        "p99 ms",
        "miss rate",
    ]
    print(format_table(headers, rows, title="Experiment 1 replayed in the twin"))
    floor = None
    if not args.fast and args.floor_s > 0 and results:
        work_s = float(np.median([r["tick_p50_ms"] for r in results.values()])) * 1e-3
        floor = machine_floor(work_s, args.rate_hz, args.floor_s)
        print(
            f"machine floor: a thread busy {floor['work_ms']:.2f} ms per {1e3 / args.rate_hz:.1f}"
            f" ms tick misses {floor['deadline_miss_rate']:.4f} of {floor['ticks']} deadlines"
        )
    doc = {
        "mode": "fast" if args.fast else "realtime",
        "cell": cell.name,
        "sequence": list(sequence),
        "move_s": args.move_s,
        "dwell_s": args.dwell_s,
        "rate_hz": args.rate_hz,
        "methods": results,
        "machine_floor": floor,
    }
    write_json(args.json, "replicate", doc)
    if args.png is not None:
        _figure(args.png, results, records)
        print(f"figure: {args.png}")
    return 0


def _parse_counts(text: str) -> list[int]:
    from server.errors import ServerError

    try:
        counts = [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        counts = []
    if not counts or any(not 1 <= n <= 15 for n in counts):
        raise ServerError(f"--followers: need comma-separated counts in 1..15, got {text!r}")
    return counts


def _run_followers(args: argparse.Namespace, method: str, sequence: tuple[str, ...]) -> int:
    """`--followers N,...`: one real-time run per cell size, its machine floor right after."""
    from mapping.api import fit
    from sim.cell_file import check_cell
    from sim.ik import build_ik_model
    from sim.scene import build_model

    counts = _parse_counts(args.followers)
    names = ("red", "blue", "green", "yellow")
    rows, sizes = [], {}
    for n in counts:
        cell = followers_cell(n)
        check_cell(cell, source=cell.name)  # no arms collide at home, every box reachable
        src = cell.primary.keypoint_array(names)
        maps = {f.name: fit(method, src, f.keypoint_array(names)) for f in cell.followers}
        models = (build_model(cell), build_ik_model(cell))
        timers: dict[str, list[float]] | None = {} if args.fast else None
        res = _trial(
            method,
            maps,
            realtime=not args.fast,
            feedforward=True,
            move_s=args.move_s,
            dwell_s=args.dwell_s,
            rate_hz=args.rate_hz,
            models=models,
            cell=cell,
            sequence=sequence,
            timers=timers,
        )
        res.pop("record")
        breakdown = None
        if timers is not None:
            from sim.core import STEP_PARTS

            # Medians over ticks: a shared machine's stalls would swamp means.
            per_tick = {k: np.array(v) for k, v in timers.items()}
            core_parts = sum(per_tick[k] for k in STEP_PARTS)
            breakdown = {k: 1e3 * float(np.median(v)) for k, v in per_tick.items()}
            breakdown["core_rest"] = 1e3 * float(np.median(per_tick["step"] - core_parts))
        settled = {k: v["settled_error_max_mm"] for k, v in res["followers"].items()}
        floor = None
        if not args.fast and args.floor_s > 0:
            floor = machine_floor(res["tick_p50_ms"] * 1e-3, args.rate_hz, args.floor_s)
        size = {
            "arms": n + 1,
            "loop_rate_hz": res["loop_rate_hz"],
            "tick_p50_ms": res["tick_p50_ms"],
            "tick_p99_ms": res["tick_p99_ms"],
            "deadline_misses": res["deadline_misses"],
            "deadline_miss_rate": res["deadline_miss_rate"],
            "ticks": res["ticks"],
            "settled_error_max_mm": settled,
            "worst_settled_error_mm": max(settled.values()),
            "mujoco_warnings": res["mujoco_warnings"],
            "machine_floor": floor,
            "profile_ms_per_tick": breakdown,
        }
        sizes[str(n)] = size
        if breakdown is not None:
            parts = ", ".join(f"{k} {v:.3f}" for k, v in breakdown.items())
            print(f"1+{n} median ms per tick: {parts}", flush=True)
        rows.append(
            [
                f"1+{n}",
                size["loop_rate_hz"],
                size["tick_p50_ms"],
                size["tick_p99_ms"],
                size["deadline_miss_rate"],
                None if floor is None else floor["deadline_miss_rate"],
                size["worst_settled_error_mm"],
            ]
        )
    headers = ["arms", "rate Hz", "p50 ms", "p99 ms", "miss rate", "floor miss", "settled max mm"]
    title = f"Many followers: Experiment 1 on the primary, {method} maps, {args.rate_hz:g} Hz"
    print(format_table(headers, rows, title=title))
    doc = {
        "mode": "fast" if args.fast else "realtime",
        "method": method,
        "sequence": list(sequence),
        "move_s": args.move_s,
        "dwell_s": args.dwell_s,
        "rate_hz": args.rate_hz,
        "floor_s": args.floor_s,
        "followers": sizes,
    }
    write_json(args.json, "replicate_followers", doc)
    return 0
