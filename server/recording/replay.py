"""Replay: drive the twin along a recorded arm's joint trajectory, and measure how closely its
TCP follows the recorded path.

Each recorded tick i: command `v = cmd_i + kp (q_i - q)` (the recorded joint velocity command
plus a P correction toward the recorded joint positions), clipped to the loop's hard joint
speed bound, then step the twin by the tick's duration on the loop's clock. The TCP of the
replayed joints (forward kinematics in the workspace frame, as the loop computes it) is
compared with the recorded TCP at every tick.

Only the twin: the arm is placed at the recorded start pose by teleporting it, which a real
arm cannot do (a real replay needs an engaged approach move under the watchdog first).
"""

from __future__ import annotations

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
        self.data.qpos[self._qadr] = q
        self._mj.mj_kinematics(self.model, self.data)
        p = self.data.site_xpos[self._site]
        return self._T_ws_world[:3, :3] @ p + self._T_ws_world[:3, 3]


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
    err = np.linalg.norm(path[good] - recorded[good], axis=1)
    return ReplayResult(
        robot=robot,
        ticks=len(idx),
        duration_s=float(t[-1] - t[0]),
        wall_s=time.perf_counter() - wall0,
        max_error_m=float(err.max()) if len(err) else float("nan"),
        mean_error_m=float(err.mean()) if len(err) else float("nan"),
        p99_error_m=float(np.percentile(err, 99)) if len(err) else float("nan"),
        path_m=path,
        recorded_m=recorded,
    )
