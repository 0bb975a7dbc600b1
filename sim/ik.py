"""One mink QP for every arm of the cell: the paper's
`min sum_i |J_i theta_dot_i - x_dot_i|^2 + lambda |theta_dot_i|^2` with joint position and
velocity limits, solved with daqp.

The P law `x_dot = kp (x - x_bar)` is mink's frame task with gain `kp dt` (mink solves for the
displacement `dq = theta_dot dt` that removes `gain` times the pose error). A feed-forward
velocity `(v, w)` enters by shifting the task's target by `(v, w) / kp`, so that
`kp (x_target + x_ff / kp - x_bar) = kp (x_target - x_bar) + x_ff`.

The QP is mink's, assembled faster: mink's frame and damping tasks give the weighted
residuals, `H = W^T W + damping I`, `c = -W^T e` exactly as `mink.build_ik` forms them, and
mink's configuration and velocity limits (both bounds on each joint's displacement, for the
hinge joints of an arm) go to daqp as simple bounds instead of 4 nv inequality rows through
qpsolvers. That takes ~60 % off the solve; `reference=True` solves with `mink.solve_ik`
itself, and the tests hold the two to the same answer.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import daqp
import mujoco
import numpy as np

from sim.config import CellConfig
from sim.errors import SimError
from sim.poses import quat_exp_wxyz, quat_mul_wxyz
from sim.scene import build_spec

if TYPE_CHECKING:
    import mink


def build_ik_model(cell: CellConfig) -> mujoco.MjModel:
    """The cell's arms without gripper joints, equalities, actuators or meshes' contacts:
    what the IK needs (nv = 6 per arm, same `"{arm}/tcp"` sites as the twin)."""
    spec = build_spec(cell)
    for eq in list(spec.equalities):
        spec.delete(eq)
    for act in list(spec.actuators):
        spec.delete(act)
    for arm in cell.arms:
        keep = {f"{arm.name}/{j}" for j in arm.joint_names}
        for joint in list(spec.joints):
            if joint.name.startswith(f"{arm.name}/") and joint.name not in keep:
                spec.delete(joint)
    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            geom.contype = geom.conaffinity = 0
    try:
        return spec.compile()
    except ValueError as exc:
        raise SimError(f"ik: could not compile the IK model: {exc}") from exc


@dataclass(frozen=True)
class IkResult:
    """velocities: robot -> (6,) joint velocities [rad/s]; tcp_velocity: robot -> (3,)
    linear tcp velocity those produce, world frame [m/s]."""

    velocities: Mapping[str, np.ndarray]
    tcp_velocity: Mapping[str, np.ndarray]


class IkSolver:
    """The QP IK of a cell. Not thread-safe: one owner (the control loop's thread)."""

    def __init__(
        self,
        cell: CellConfig,
        *,
        kp: float,
        dt_s: float,
        damping: float,
        orientation_cost: float,
        max_joint_speed_rps: float,
        model: mujoco.MjModel | None = None,
        solver: str = "daqp",
        reference: bool = False,
    ) -> None:
        if not 0 < kp * dt_s <= 1:
            raise SimError(f"ik: kp * dt = {kp * dt_s} must lie in (0, 1]")
        self.cell = cell
        self.model = build_ik_model(cell) if model is None else model
        self.kp = float(kp)
        self.dt_s = float(dt_s)
        self.solver = solver
        # mink (and qpsolvers) take ~1 s to import: only when a loop is built.
        import mink

        self._mink: Any = mink
        self.configuration = mink.Configuration(self.model)
        self._qadr: dict[str, np.ndarray] = {}
        self._dadr: dict[str, np.ndarray] = {}
        self._site: dict[str, int] = {}
        self.tasks: dict[str, mink.FrameTask] = {}
        velocities: dict[str, float] = {}
        for arm in cell.arms:
            names = [f"{arm.name}/{j}" for j in arm.joint_names]
            self._qadr[arm.name] = np.array([self.model.joint(n).qposadr[0] for n in names])
            self._dadr[arm.name] = np.array([self.model.joint(n).dofadr[0] for n in names])
            self._site[arm.name] = self.model.site(f"{arm.name}/tcp").id
            self.tasks[arm.name] = mink.FrameTask(
                f"{arm.name}/tcp",
                "site",
                position_cost=1.0,
                orientation_cost=orientation_cost,
                gain=self.kp * self.dt_s,
            )
            velocities.update({n: max_joint_speed_rps for n in names})
        self._damping = mink.DampingTask(self.model, cost=damping)
        self._limits = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(self.model, velocities),
        ]
        self._jacp = np.zeros((3, self.model.nv))
        self._jac_cache: dict[str, np.ndarray] = {}
        self.reference = bool(reference)
        self._prepare_bounds()

    def _prepare_bounds(self) -> None:
        """Fixed parts of the fast QP: the damping term and the joints' bound data."""
        model = self.model
        nv = model.nv
        hinge_or_slide = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        if model.nq != nv or any(int(t) not in hinge_or_slide for t in model.jnt_type):
            # Bounds on dq need qpos and qvel to share coordinates.
            self.reference = True
            return
        # The damping task's residual is constant for hinge and slide joints.
        w_d, e_d, mu_d = self._damping.compute_qp_residual(self.configuration)
        self._H_fixed = w_d.T @ w_d
        self._H_fixed.flat[:: nv + 1] += 1e-12 + mu_d  # mink.solve_ik's default damping
        self._c_fixed = -(e_d @ w_d)
        config_limit, velocity_limit = self._limits
        self._pos_idx = np.asarray(config_limit.indices, dtype=int)
        self._pos_gain = float(config_limit.gain)
        self._pos_lower = np.asarray(config_limit.lower, dtype=float)[self._pos_idx]
        self._pos_upper = np.asarray(config_limit.upper, dtype=float)[self._pos_idx]
        self._vel_idx = np.asarray(velocity_limit.indices, dtype=int)
        self._vel_limit = np.asarray(velocity_limit.limit, dtype=float)
        self._A_none = np.zeros((0, nv))
        self._sense = np.zeros(nv, dtype=np.intc)

    def set_joint_positions(self, positions: Mapping[str, np.ndarray]) -> None:
        """Measured joint positions per robot (6,) [rad]; runs forward kinematics."""
        q = self.configuration.data.qpos.copy()
        for robot, adr in self._qadr.items():
            q[adr] = positions[robot]
        self.configuration.update(q)
        self._jac_cache.clear()

    def tcp_pose(self, robot: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the robot's tcp at the last set positions: (3,) [m], (4,) wxyz."""
        d = self.configuration.data
        sid = self._site[robot]
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, d.site_xmat[sid])
        return d.site_xpos[sid].copy(), wxyz

    def tcp_linear_jacobian(self, robot: str) -> np.ndarray:
        """(3, 6) linear tcp Jacobian (world frame) of the robot's joints at the last set
        positions (computed once per `set_joint_positions`; do not modify)."""
        J = self._jac_cache.get(robot)
        if J is None:
            mujoco.mj_jacSite(
                self.model, self.configuration.data, self._jacp, None, self._site[robot]
            )
            J = self._jac_cache[robot] = self._jacp[:, self._dadr[robot]].copy()
        return J

    def solve(
        self,
        targets: Mapping[str, tuple[np.ndarray, np.ndarray]],
        feedforward: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> IkResult:
        """Joint velocities that drive each robot's tcp to its world target.

        targets: robot -> ((3,) position [m], (4,) wxyz), world frame; robots missing here are
        held still. feedforward: robot -> ((3,) linear [m/s], (3,) angular [rad/s]) velocity
        added to the P law, world frame.
        """
        mink = self._mink
        tasks: list[mink.Task] = []
        for robot, (p, wxyz) in targets.items():
            if feedforward is not None and robot in feedforward:
                v, w = feedforward[robot]
                p = p + v / self.kp
                wxyz = quat_mul_wxyz(quat_exp_wxyz(w / self.kp), wxyz)
            task = self.tasks[robot]
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(wxyz), p))
            tasks.append(task)
        if self.reference:
            tasks.append(self._damping)
            try:
                v_all = mink.solve_ik(
                    self.configuration, tasks, self.dt_s, self.solver, limits=self._limits
                )
            except mink.NoSolutionFound as exc:
                raise SimError(f"ik: the QP has no solution ({exc})") from exc
        else:
            v_all = self._solve_fast(tasks)
        velocities: dict[str, np.ndarray] = {}
        tcp_velocity: dict[str, np.ndarray] = {}
        for robot, dadr in self._dadr.items():
            qd = v_all[dadr] if robot in targets else np.zeros(len(dadr))
            velocities[robot] = qd
            tcp_velocity[robot] = self.tcp_linear_jacobian(robot) @ qd
        return IkResult(velocities=velocities, tcp_velocity=tcp_velocity)

    def _solve_fast(self, tasks: list[Any]) -> np.ndarray:
        """mink's QP (see the module docstring) with the limits as simple bounds: (nv,)."""
        H = self._H_fixed.copy()
        c = self._c_fixed.copy()
        nv = self.model.nv
        for task in tasks:
            w, e, mu = task.compute_qp_residual(self.configuration)
            H += w.T @ w
            H.flat[:: nv + 1] += mu
            c -= e @ w
        dt = self.dt_s
        upper = np.full(nv, 1e30)
        lower = np.full(nv, -1e30)
        q = self.configuration.data.qpos[self._pos_idx]
        upper[self._pos_idx] = self._pos_gain * (self._pos_upper - q)
        lower[self._pos_idx] = -self._pos_gain * (q - self._pos_lower)
        vi = self._vel_idx
        upper[vi] = np.minimum(upper[vi], dt * self._vel_limit)
        lower[vi] = np.maximum(lower[vi], -dt * self._vel_limit)
        if np.any(lower > upper):
            bad = [self.model.joint(int(j)).name for j in np.flatnonzero(lower > upper)]
            raise SimError(f"ik: the QP has no solution (joints {bad} cannot reach their range)")
        x, _, exitflag, _ = daqp.solve(H, c, self._A_none, upper, lower, self._sense)
        if exitflag <= 0:
            raise SimError(f"ik: the QP has no solution (daqp exit flag {exitflag})")
        return np.asarray(x) / dt
