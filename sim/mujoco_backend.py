"""`MujocoBackend`: the in-process MuJoCo twin behind the `RobotBackend` interface.

Each arm joint has a velocity servo (like a UR's joint velocity controller) and the arms are
gravity compensated, so a joint velocity command is tracked within a few milliseconds. Commands
are buffered and applied at the next `step`; MjData is touched under one lock, so the loop's
thread can step while others read state or send commands.
"""

from __future__ import annotations

import math
import threading
import time

import mujoco
import numpy as np

from sim.backend import JointState
from sim.config import CellConfig
from sim.errors import BackendError
from sim.scene import GRIPPER_CLOSED_RAD, build_model


class MujocoBackend:
    """The twin of `cell` (a RobotBackend). `model`: a compiled `build_model(cell)` to reuse."""

    def __init__(self, cell: CellConfig, model: mujoco.MjModel | None = None) -> None:
        self.cell = cell
        self.model = build_model(cell) if model is None else model
        self.data = mujoco.MjData(self.model)
        self._lock = threading.Lock()
        self._closed = False
        self._seq = 0
        self._pending_s = 0.0
        self._qadr: dict[str, np.ndarray] = {}
        self._dadr: dict[str, np.ndarray] = {}
        self._act: dict[str, np.ndarray] = {}
        self._grip_act: dict[str, int] = {}
        self._grip_q: dict[str, int] = {}
        self._cmd: dict[str, np.ndarray] = {}
        self._grip_cmd: dict[str, float] = {}
        for arm in cell.arms:
            try:
                names = [f"{arm.name}/{j}" for j in arm.joint_names]
                self._qadr[arm.name] = np.array([self.model.joint(n).qposadr[0] for n in names])
                self._dadr[arm.name] = np.array([self.model.joint(n).dofadr[0] for n in names])
                self._act[arm.name] = np.array([self.model.actuator(n).id for n in names])
                if arm.gripper != "none":
                    self._grip_act[arm.name] = self.model.actuator(f"{arm.name}/gripper").id
                    self._grip_q[arm.name] = self.model.joint(
                        f"{arm.name}/gripper/finger_joint"
                    ).qposadr[0]
            except KeyError as exc:
                raise BackendError(
                    f"mujoco backend: the model lacks {exc} of arm {arm.name}"
                ) from exc
            self._cmd[arm.name] = np.zeros(len(arm.joint_names))
            self._grip_cmd[arm.name] = 0.0
        self.reset()

    # RobotBackend -------------------------------------------------------------------------
    @property
    def robots(self) -> tuple[str, ...]:
        return self.cell.names

    def joint_names(self, robot: str) -> tuple[str, ...]:
        self._check_robot(robot)
        return self.cell.arm(robot).joint_names

    def read_state(self, robot: str) -> JointState:
        self._check_robot(robot)
        with self._lock:
            if self._closed:
                raise BackendError("mujoco backend: closed")
            q = self.data.qpos[self._qadr[robot]].copy()
            qd = self.data.qvel[self._dadr[robot]].copy()
            gq = self._grip_q.get(robot)
            grip = math.nan if gq is None else float(self.data.qpos[gq]) / GRIPPER_CLOSED_RAD
            seq = self._seq
        return JointState(
            robot=robot,
            names=self.cell.arm(robot).joint_names,
            positions=q,
            velocities=qd,
            stamp_s=time.monotonic(),
            seq=seq,
            gripper=grip if math.isnan(grip) else min(1.0, max(0.0, grip)),
        )

    def send_joint_velocities(self, robot: str, velocities: np.ndarray) -> None:
        self._check_robot(robot)
        v = np.asarray(velocities, dtype=float)
        n = len(self._qadr[robot])
        if v.shape != (n,):
            raise BackendError(f"velocities: robot {robot} takes ({n},), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise BackendError(f"velocities: robot {robot} got a non-finite command {v}")
        with self._lock:
            if self._closed:
                raise BackendError("mujoco backend: closed")
            self._cmd[robot] = v.copy()

    def send_gripper(self, robot: str, closure: float) -> None:
        self._check_robot(robot)
        c = float(closure)
        if not 0.0 <= c <= 1.0:
            raise BackendError(f"closure: must lie in [0, 1], got {closure!r}")
        with self._lock:
            if self._closed:
                raise BackendError("mujoco backend: closed")
            self._grip_cmd[robot] = c

    def step(self, dt_s: float) -> None:
        """Advance the physics by dt_s, in whole MuJoCo steps (2 ms); the remainder carries
        over to the next call, so simulated time follows the sum of the dt_s given."""
        if not np.isfinite(dt_s) or dt_s <= 0:
            raise BackendError(f"dt_s: must be a positive time, got {dt_s!r}")
        ts = self.model.opt.timestep
        with self._lock:
            self._pending_s += dt_s
            n = int(self._pending_s / ts + 1e-6)
            self._pending_s -= n * ts
            if self._closed:
                raise BackendError("mujoco backend: closed")
            for robot, act in self._act.items():
                self.data.ctrl[act] = self._cmd[robot]
                if robot in self._grip_act:
                    grip_ctrl = self._grip_cmd[robot] * GRIPPER_CLOSED_RAD
                    self.data.ctrl[self._grip_act[robot]] = grip_ctrl
            for _ in range(n):
                mujoco.mj_step(self.model, self.data)
            self._seq += 1

    def close(self) -> None:
        with self._lock:
            for robot in self._cmd:
                self._cmd[robot] = np.zeros_like(self._cmd[robot])
            self.data.ctrl[:] = 0.0
            self._closed = True

    # Twin-only helpers ---------------------------------------------------------------------
    def reset(self, keyframe: str = "home") -> None:
        """Every arm back to the keyframe, at rest, commands zeroed."""
        with self._lock:
            try:
                key = self.model.key(keyframe).id
            except KeyError as exc:
                raise BackendError(f"keyframe: the model has no keyframe {keyframe!r}") from exc
            mujoco.mj_resetDataKeyframe(self.model, self.data, key)
            mujoco.mj_forward(self.model, self.data)
            self._pending_s = 0.0
            for robot in self._cmd:
                self._cmd[robot] = np.zeros_like(self._cmd[robot])
                self._grip_cmd[robot] = 0.0

    def set_joint_positions(self, robot: str, positions: np.ndarray) -> None:
        """Teleport an arm (at rest) to joint positions (6,) [rad]: for tests and setup."""
        self._check_robot(robot)
        q = np.asarray(positions, dtype=float)
        if q.shape != (len(self._qadr[robot]),) or not np.all(np.isfinite(q)):
            raise BackendError(
                f"positions: robot {robot} takes finite ({len(self._qadr[robot])},), got {q.shape}"
            )
        with self._lock:
            self.data.qpos[self._qadr[robot]] = q
            self.data.qvel[self._dadr[robot]] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def qpos(self) -> np.ndarray:
        """(nq,) copy of the whole twin's joint positions (for viewers and renderers, which
        run forward kinematics on their own MjData)."""
        with self._lock:
            return self.data.qpos.copy()

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        with self._lock:
            return float(self.data.time)

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far, by name (empty when there were none)."""
        with self._lock:
            return {
                mujoco.mjtWarning(i).name: int(self.data.warning[i].number)
                for i in range(len(self.data.warning))
                if self.data.warning[i].number
            }

    def _check_robot(self, robot: str) -> None:
        if robot not in self._qadr:
            raise BackendError(f"robot: unknown robot {robot!r}; this twin has {list(self.robots)}")
