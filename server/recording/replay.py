"""Replay: drive the twin along a recorded arm's joint trajectory, and measure how closely its
TCP follows the recorded path.

Each recorded tick i: command `v = cmd_i + kp (q_i - q)` (the recorded joint velocity command
plus a P correction toward the recorded joint positions), clipped to the loop's hard joint
speed bound, then step the twin by the tick's duration on the loop's clock. The TCP of the
replayed joints (forward kinematics in the workspace frame, as the loop computes it) is
compared with the recorded TCP at every tick.

`replay` is the twin's: it is placed at the recorded start by teleporting it. A robot that
cannot teleport (`replay_on_robot`, over Zenoh) first gets an approach move at the loop's
joint speed bound, then the same per-tick commands at the recorded times, a command every
loop period so that the robot side's watchdog stays fed.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.errors import InvalidInputError, NotFoundError
from server.recording.reader import Episode

#: P gain toward the recorded joint positions [1/s].
KP = 20.0


@dataclass(frozen=True)
class ReplayResult:
    """ticks replayed, their span [s], the wall time it took, and the TCP path error
    |replayed - recorded| [m] (max, mean, p99); path_m: (N, 3) replayed TCP positions."""

    robot: str
    ticks: int
    duration_s: float
    wall_s: float
    max_error_m: float
    mean_error_m: float
    p99_error_m: float
    path_m: np.ndarray
    recorded_m: np.ndarray


class _Fk:
    """TCP pose of an arm at joint positions, in its workspace frame."""

    def __init__(self, cell: Any, robot: str) -> None:
        import mujoco

        from sim.ik import build_ik_model

        self._mj = mujoco
        self.model = build_ik_model(cell)
        self.data = mujoco.MjData(self.model)
        arm = cell.arm(robot)
        self._qadr = np.array(
            [self.model.joint(f"{robot}/{j}").qposadr[0] for j in arm.joint_names]
        )
        self._site = self.model.site(f"{robot}/tcp").id
        self._T_ws_world = np.linalg.inv(arm.T_world_workspace)

    def position(self, q: np.ndarray) -> np.ndarray:
        return self.pose(q)[0]

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), wxyz (4,)) of the TCP in the workspace frame."""
        from sim.poses import mat_to_wxyz

        self.data.qpos[self._qadr] = q
        self._mj.mj_kinematics(self.model, self.data)
        p = self.data.site_xpos[self._site]
        R = self._T_ws_world[:3, :3] @ self.data.site_xmat[self._site].reshape(3, 3)
        return self._T_ws_world[:3, :3] @ p + self._T_ws_world[:3, 3], mat_to_wxyz(R)


def _path_error(path: np.ndarray, recorded: np.ndarray) -> dict[str, float]:
    """max, mean and p99 of |path - recorded| [m] (NaN when nothing to compare)."""
    err = np.linalg.norm(path - recorded, axis=1)
    if not len(err):
        return {"max_error_m": math.nan, "mean_error_m": math.nan, "p99_error_m": math.nan}
    return {
        "max_error_m": float(err.max()),
        "mean_error_m": float(err.mean()),
        "p99_error_m": float(np.percentile(err, 99)),
    }


def replay(
    episode: Episode,
    robot: str,
    cell: Any,
    *,
    max_joint_speed_rps: float = 2.0,
    kp: float = KP,
    realtime: bool = False,
) -> ReplayResult:
    """Replay `robot`'s recorded joint path on a fresh twin of `cell` (see the module doc).

    realtime: pace the ticks at their recorded spacing (else as fast as it computes)."""
    from sim.mujoco_backend import MujocoBackend

    if robot not in episode.arms:
        raise NotFoundError(
            f"robot: {robot!r} was not recorded in this episode (it has {list(episode.arms)})",
            field="robot",
        )
    track = episode.arms[robot]
    ok = np.isfinite(track.q).all(axis=1)
    if ok.sum() < 2:
        raise InvalidInputError(f"episode: fewer than 2 ticks with joint states of {robot}")
    idx = np.flatnonzero(ok)
    q_rec = track.q[idx]
    cmd = np.nan_to_num(track.cmd[idx], nan=0.0)
    # The loop's own clock: the time each tick really stepped the twin (a late tick steps it
    # by what passed), so replaying those steps replays the same motion.
    t = episode.loop_time_s[idx]
    recorded = track.tcp_p[idx]
    backend = MujocoBackend(cell)
    fk = _Fk(cell, robot)
    path = np.zeros((len(idx), 3))
    wall0 = time.perf_counter()
    try:
        backend.set_joint_positions(robot, q_rec[0])
        for i in range(len(idx)):
            q = backend.read_state(robot).positions
            path[i] = fk.position(q)
            if i + 1 == len(idx):
                break
            dt = float(t[i + 1] - t[i])
            v = cmd[i] + kp * (q_rec[i] - q)
            v = np.clip(v, -max_joint_speed_rps, max_joint_speed_rps)
            backend.send_joint_velocities(robot, v)
            backend.step(dt)
            if realtime:
                delay = wall0 + (t[i + 1] - t[0]) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        backend.send_joint_velocities(robot, np.zeros(6))
    finally:
        backend.close()
    good = np.isfinite(recorded).all(axis=1)
    return ReplayResult(
        robot=robot,
        ticks=len(idx),
        duration_s=float(t[-1] - t[0]),
        wall_s=time.perf_counter() - wall0,
        **_path_error(path[good], recorded[good]),
        path_m=path,
        recorded_m=recorded,
    )


# ---------------------------------------------------------------------------- a real arm


@dataclass(frozen=True)
class RobotReplayResult:
    """A replay on a robot backend (`replay_on_robot`). approach_s: the approach move's
    length; approach_peak_rps: the fastest joint speed the robot reported (its joint states'
    velocities) during it, against approach_bound_rps (the loop's `max_joint_speed_rps`);
    the rest as `ReplayResult`, the path being the TCP of the joint states the robot
    reported."""

    robot: str
    ticks: int
    duration_s: float
    wall_s: float
    approach_s: float
    approach_peak_rps: float
    approach_bound_rps: float
    trajectory_bound_rps: float
    max_error_m: float
    mean_error_m: float
    p99_error_m: float
    path_m: np.ndarray
    recorded_m: np.ndarray
    approach_q: np.ndarray


def arm_mismatch(recorded: dict[str, Any], live: Any) -> str | None:
    """Why the recorded arm (its entry in the episode's cell.json) is not the live cell's arm
    (a `sim.ArmConfig`), or None: a joint path replays only on the same arm, in the same
    place."""
    joints = tuple(recorded.get("joint_names") or ())
    if joints != tuple(live.joint_names):
        return f"joints {list(joints)} != the cell's {list(live.joint_names)}"
    model = recorded.get("model")  # episodes recorded before it was written have none
    if model is not None and model != live.model:
        return f"model {model!r} != the cell's {live.model!r}"
    for name in ("T_world_base", "T_world_workspace"):
        a, b = np.asarray(recorded.get(name), dtype=float), np.asarray(getattr(live, name))
        if a.shape != b.shape or not np.allclose(a, b, atol=1e-6):
            return f"{name} differs from the cell's (the arm stands elsewhere)"
    return None


def check_replayable(
    episode: Episode, robot: str, recorded_cell: dict[str, Any], cell: Any, config: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ticks to replay (loop time, joint positions, joint velocity commands, recorded
    TCP) once the episode's arm matches the cell's and every recorded pose lies inside the
    arm's box and reach (the loop's own limits, `sim.core`); raises InvalidInputError naming
    the problem otherwise."""
    from sim.safety import arm_workspace
    from sim.scene import arm_joint_limits

    if robot not in episode.arms:
        raise NotFoundError(
            f"robot: {robot!r} was not recorded in this episode (it has {list(episode.arms)})",
            field="robot",
        )
    if robot not in cell.names:
        raise InvalidInputError(f"robot: {robot!r} is not an arm of the cell {list(cell.names)}")
    arms = {a.get("name"): a for a in recorded_cell.get("arms", ()) if isinstance(a, dict)}
    if robot not in arms:
        raise InvalidInputError(f"episode: its cell.json has no arm {robot!r}")
    why = arm_mismatch(arms[robot], cell.arm(robot))
    if why is not None:
        raise InvalidInputError(f"robot: the episode's {robot} is not the cell's: {why}")
    track = episode.arms[robot]
    ok = np.isfinite(track.q).all(axis=1)
    if ok.sum() < 2:
        raise InvalidInputError(f"episode: fewer than 2 ticks with joint states of {robot}")
    idx = np.flatnonzero(ok)
    fk = _Fk(cell, robot)
    workspace = arm_workspace(cell.arm(robot), config)
    limits = list(arm_joint_limits(cell.arm(robot)).values())
    q_rec = track.q[idx]
    for n, i in enumerate(idx):
        q = q_rec[n]
        for j, (lo, hi) in enumerate(limits):
            if not lo <= q[j] <= hi:
                raise InvalidInputError(
                    f"episode: {robot} tick {i}: joint {j} at {q[j]:.3f} rad is outside its "
                    f"limits [{lo:.3f}, {hi:.3f}]"
                )
        p, wxyz = fk.pose(q)
        why = workspace.violation(p, wxyz)
        if why is not None:
            where = "the start" if n == 0 else f"tick {i}"
            raise InvalidInputError(f"episode: {robot} at {where}: {why}")
    cmd = np.nan_to_num(track.cmd[idx], nan=0.0)
    return episode.loop_time_s[idx], q_rec, cmd, track.tcp_p[idx]


def replay_on_robot(
    episode: Episode,
    robot: str,
    recorded_cell: dict[str, Any],
    cell: Any,
    backend: Any,
    config: Any,
    *,
    kp: float = KP,
    state_timeout_s: float = 3.0,
    settle_rad: float = 2e-3,
) -> RobotReplayResult:
    """Replay `robot`'s recorded joint path on `backend` (a robot that cannot teleport, e.g.
    `ZenohBackend`) of `cell`, under the limits of `config` (a `sim.LoopConfig`);
    recorded_cell: the episode's cell.json.

    1. Checks (`check_replayable`): the arm is the cell's, every pose inside its limits.
    2. Approach: a minimum-jerk joint move from where the arm is to the recorded start, timed
       so that no joint exceeds `config.max_joint_speed_rps` (plus a P correction, clipped to
       that bound), then held until every joint is within `settle_rad` of the start.
    3. The recorded ticks at their recorded times (wall clock): the recorded command plus a P
       correction toward the recorded joints, clipped to the loop's hard joint speed bound
       (`max_joint_speed_rps * hard_joint_speed_factor`, what the loop itself commands within).

    A command goes out every `1 / config.rate_hz` s throughout, so the robot side's watchdog
    stays fed, and stops the arm if this process dies. On any error (a backend fault: stale
    states, a lost link) and on KeyboardInterrupt the arm gets zero velocity before the
    exception propagates."""
    from sim.errors import BackendError
    from sim.safety import smoothstep, smoothstep_rate

    t_rec, q_rec, cmd, recorded = check_replayable(episode, robot, recorded_cell, cell, config)
    if hasattr(backend, "wait_for_states") and not backend.wait_for_states(state_timeout_s):
        raise BackendError(
            f"backend: no fresh joint states of {robot} within {state_timeout_s} s "
            f"({backend.fault(robot) if hasattr(backend, 'fault') else 'no state'})"
        )
    from sim.thread_priority import raise_thread_priority

    # The loop's own class (SCHED_FIFO where allowed, as `replica controller`): a replay
    # descheduled for longer than the robot side's watchdog (0.1 s) would see the arm stop
    # and the path fall behind.
    raise_thread_priority(config.sched_fifo_priority, config.thread_nice)
    period = 1.0 / config.rate_hz
    bound = float(config.max_joint_speed_rps)
    hard = bound * float(config.hard_joint_speed_factor)
    fk = _Fk(cell, robot)
    zero = np.zeros(len(q_rec[0]))
    wall0 = time.perf_counter()
    approach_q: list[np.ndarray] = []
    approach_v: list[float] = []
    path = np.full((len(q_rec), 3), np.nan)

    def tick(t_next: float) -> None:
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)

    try:
        # -- approach ------------------------------------------------------------------
        q0 = backend.read_state(robot).positions.copy()
        delta = q_rec[0] - q0
        peak_rate = smoothstep_rate(0.5)  # the minimum-jerk profile's peak, times dq / T
        length = max(float(np.abs(delta).max()) * peak_rate / bound, period)
        t0 = time.perf_counter()
        settle_deadline = t0 + length + 5.0
        n = 0
        while True:
            now = time.perf_counter()
            state = backend.read_state(robot)
            q = state.positions
            approach_q.append(q.copy())
            approach_v.append(float(np.abs(state.velocities).max()))
            s = (now - t0) / length
            if s >= 1.0 and np.abs(q_rec[0] - q).max() <= settle_rad:
                break
            if now > settle_deadline:
                raise BackendError(
                    f"replay: {robot} did not reach the recorded start within 5 s after the "
                    f"approach (off by {np.abs(q_rec[0] - q).max():.4f} rad)"
                )
            q_des = q0 + delta * smoothstep(s)
            v = delta * (smoothstep_rate(s) / length) + kp * (q_des - q)
            backend.send_joint_velocities(robot, np.clip(v, -bound, bound))
            n += 1
            tick(t0 + n * period)
        # -- the recorded ticks ---------------------------------------------------------
        rel = t_rec - t_rec[0]
        start = time.perf_counter()
        n = 0
        while True:
            elapsed = time.perf_counter() - start
            i = min(int(np.searchsorted(rel, elapsed, side="right")) - 1, len(rel) - 1)
            q = backend.read_state(robot).positions
            if np.isnan(path[i]).all():
                path[i] = fk.position(q)
            if elapsed >= rel[-1]:
                break
            v = cmd[i] + kp * (q_rec[i] - q)
            backend.send_joint_velocities(robot, np.clip(v, -hard, hard))
            n += 1
            tick(start + n * period)
        backend.send_joint_velocities(robot, zero)
    except BaseException:
        with contextlib.suppress(Exception):
            backend.send_joint_velocities(robot, zero)
        raise
    good = np.isfinite(recorded).all(axis=1) & np.isfinite(path).all(axis=1)
    return RobotReplayResult(
        robot=robot,
        ticks=int(good.sum()),
        duration_s=float(rel[-1]),
        wall_s=time.perf_counter() - wall0,
        approach_s=length,
        approach_peak_rps=max(approach_v, default=0.0),
        approach_bound_rps=bound,
        trajectory_bound_rps=hard,
        **_path_error(path[good], recorded[good]),
        path_m=path,
        recorded_m=recorded,
        approach_q=np.array(approach_q),
    )
