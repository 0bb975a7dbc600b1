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
hinge joints of an arm) are simple bounds instead of 4 nv inequality rows through qpsolvers.
`reference=True` solves with `mink.solve_ik` itself, and the tests hold the two to the same
answer.

Arms share no joints, so the QP is block diagonal: one 6 x 6 problem per arm, solved exactly
on its own (a tcp task's residual is zero outside its arm's columns, damping is diagonal,
bounds are per joint). All arms' unconstrained optima come from one batched `np.linalg.solve`;
only an arm whose optimum breaks a bound goes to daqp. The cost per arm no longer grows with the
cell (a single QP over 6 N joints did: (6 N)^2 Hessian updates per task).

The IK model is the twin without geoms, cameras, lights, gripper joints or actuators, its
jointless bodies fused (`fusestatic`): forward kinematics of 1 + 7 arms ~3x faster than on the
full twin, the same tcp poses.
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
    # Only the tcp sites and the arm joints matter to the IK: every geom, camera and light
    # would cost forward kinematics each tick.
    for kind in (spec.geoms, spec.cameras, spec.lights):
        for item in list(kind):
            spec.delete(item)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    spec.compiler.fusestatic = True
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
        self._jacr = np.zeros((3, self.model.nv))
        try:
            from mink.lie import _lie_ops_c as native
        except ImportError:  # mink without its C helpers: mink.solve_ik itself
            native = None
        self._native: Any = native
        n_arms = len(cell.arms)
        self._jac_all = np.zeros((n_arms, 6, self.model.nv))
        first = next(iter(self.tasks.values()))
        self._cost = np.tile(np.asarray(first.cost, dtype=float), (n_arms, 1))
        self._gain = float(first.gain)
        self._lm = float(first.lm_damping)
        self._jac_cache: dict[str, np.ndarray] = {}
        self.reference = bool(reference) or native is None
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
        # Per arm: its block of the (diagonal-blocked) fixed Hessian and gradient.
        self._blocks: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for robot, dadr in self._dadr.items():
            H_b = self._H_fixed[np.ix_(dadr, dadr)]
            off = self._H_fixed[np.ix_(dadr, np.setdiff1d(np.arange(nv), dadr))]
            if np.any(off != 0):
                self.reference = True  # coupled arms: the block solve would not be exact
                return
            self._blocks[robot] = (H_b, self._c_fixed[dadr])
        self._plans: dict[tuple[str, ...], tuple[Any, ...]] = {}
        self._diag = np.arange(6)
        self._A_arm = np.zeros((0, 6))
        self._sense_arm = np.zeros(6, dtype=np.intc)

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
        robots: list[str] = []
        poses: list[tuple[np.ndarray, np.ndarray]] = []
        for robot, (p, wxyz) in targets.items():
            if feedforward is not None and robot in feedforward:
                v, w = feedforward[robot]
                p = p + v / self.kp
                wxyz = quat_mul_wxyz(quat_exp_wxyz(w / self.kp), wxyz)
            if not self.reference:
                robots.append(robot)
                poses.append((p, wxyz))
                continue
            task = self.tasks[robot]
            task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(wxyz), p))
            tasks.append(task)
            robots.append(robot)
        if self.reference:
            tasks.append(self._damping)
            try:
                v_all = mink.solve_ik(
                    self.configuration, tasks, self.dt_s, self.solver, limits=self._limits
                )
            except mink.NoSolutionFound as exc:
                raise SimError(f"ik: the QP has no solution ({exc})") from exc
            by_robot = {r: v_all[self._dadr[r]] for r in robots}
        else:
            by_robot = self._solve_blocks(tuple(robots), poses)
        velocities: dict[str, np.ndarray] = {}
        tcp_velocity: dict[str, np.ndarray] = {}
        for robot, dadr in self._dadr.items():
            qd = by_robot[robot] if robot in by_robot else np.zeros(len(dadr))
            velocities[robot] = qd
            tcp_velocity[robot] = self.tcp_linear_jacobian(robot) @ qd
        return IkResult(velocities=velocities, tcp_velocity=tcp_velocity)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) (nv,) on the displacement: mink's configuration and velocity
        limits as simple bounds."""
        nv = self.model.nv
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
        return lower, upper

    def _plan(self, robots: tuple[str, ...]) -> tuple[Any, ...]:
        """Index data of a set of driven arms (the same set tick after tick: kept)."""
        plan = self._plans.get(robots)
        if plan is None:
            n, nv = len(robots), self.model.nv
            idx = np.array([self._dadr[r] for r in robots])  # (n, 6)
            # Flat positions of arm i's own columns in the (n, 6, nv) Jacobian buffer.
            take = (np.arange(n)[:, None, None] * 6 + np.arange(6)[None, :, None]) * nv
            take = take + idx[:, None, :]
            H0 = np.array([self._blocks[r][0] for r in robots])
            c0 = np.array([self._blocks[r][1] for r in robots])
            sites = [self._site[r] for r in robots]
            plan = self._plans[robots] = (idx, take, H0, c0, sites)
        return plan

    def _solve_blocks(
        self, robots: tuple[str, ...], poses: list[tuple[np.ndarray, np.ndarray]]
    ) -> dict[str, np.ndarray]:
        """The QP arm by arm (see the module docstring): robot -> (6,) joint velocities.

        The residuals are mink's FrameTask's (its native path: the same operations), on each
        arm's own 6 columns, batched over the arms."""
        if not robots:
            return {}
        idx, take, H0, c0, sites = self._plan(robots)
        native = self._native
        model, d = self.model, self.configuration.data
        n = len(robots)
        jac = self._jac_all[:n]
        adj = np.empty((n, 6, 6))
        jlog = np.empty((n, 6, 6))
        error = np.empty((n, 6))
        for i, (p, wxyz) in enumerate(poses):
            sid = sites[i]
            mujoco.mj_jacSite(model, d, jac[i, :3], jac[i, 3:], sid)
            xmat = d.site_xmat[sid]
            frame = native.xmat_xpos_to_wxyz_xyz(xmat, d.site_xpos[sid])
            target = np.concatenate((wxyz, p))
            adj[i] = native.se3_rotation_adjoint_from_xmat(xmat)
            error[i] = native.se3_rminus(target, frame)
            jlog[i] = native.se3_jlog(native.se3_inverse_multiply(target, frame))
        J = jac.reshape(-1)[take]  # (n, 6, 6)
        for i, robot in enumerate(robots):
            self._jac_cache[robot] = J[i, :3]
        cost = self._cost[:n]
        W = cost[:, :, None] * -(jlog @ (adj @ J))
        E = cost * (-self._gain * error)
        H = H0 + W.transpose(0, 2, 1) @ W
        if self._lm > 0:
            H[:, self._diag, self._diag] += self._lm * np.einsum("ni,ni->n", E, E)[:, None]
        c = c0 - (E[:, None, :] @ W)[:, 0]
        x = np.linalg.solve(H, -c[..., None])[..., 0]
        lower, upper = self._bounds()
        lo, up = lower[idx], upper[idx]
        for i in np.flatnonzero(((x > up) | (x < lo)).any(axis=1)):
            # A bound is active: this arm's own QP with its bounds.
            xi, _, exitflag, _ = daqp.solve(H[i], c[i], self._A_arm, up[i], lo[i], self._sense_arm)
            if exitflag <= 0:
                raise SimError(
                    f"ik: the QP of arm {robots[i]} has no solution (daqp exit flag {exitflag})"
                )
            x[i] = xi
        x /= self.dt_s
        return dict(zip(robots, x, strict=True))
