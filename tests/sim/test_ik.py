"""The IK's fast QP assembly is mink's QP: same answer as `mink.solve_ik`, limits included."""

from __future__ import annotations

import numpy as np
import pytest

from sim.errors import SimError
from sim.ik import IkSolver

KW = dict(kp=2.0, dt_s=0.002, damping=1e-3, orientation_cost=1.0, max_joint_speed_rps=2.0)


@pytest.fixture(scope="module")
def solvers(cell, paper_ik_model):
    fast = IkSolver(cell, model=paper_ik_model, **KW)
    ref = IkSolver(cell, model=paper_ik_model, reference=True, **KW)
    assert not fast.reference and ref.reference
    return fast, ref


def _positions(solver: IkSolver, cell, q_by_arm):
    solver.set_joint_positions(q_by_arm)
    return {a.name: solver.tcp_pose(a.name) for a in cell.arms}


@pytest.mark.parametrize("seed", range(4))
def test_fast_qp_equals_mink_solve_ik(solvers, cell, seed):
    fast, ref = solvers
    rng = np.random.default_rng(seed)
    home = fast.configuration.data.qpos.copy()
    for k in range(40):
        q = {}
        for arm in cell.arms:
            base = home[fast._qadr[arm.name]]
            # Some configurations near the joint limits, so that their bounds are active.
            q[arm.name] = base + rng.normal(0, 0.3, 6) if k % 2 else rng.uniform(-3.1, 3.1, 6)
        poses = _positions(fast, cell, q)
        ref.set_joint_positions(q)
        targets, ff = {}, {}
        for arm in cell.arms:
            p, w = poses[arm.name]
            step = rng.normal(size=3) * rng.choice([1e-3, 0.05, 0.5])
            targets[arm.name] = (p + step, w)
            ff[arm.name] = (rng.normal(0, 0.1, 3), rng.normal(0, 0.1, 3))
        a = fast.solve(targets, ff if k % 3 else None)
        b = ref.solve(targets, ff if k % 3 else None)
        for arm in cell.arms:
            np.testing.assert_allclose(a.velocities[arm.name], b.velocities[arm.name], atol=1e-9)
            np.testing.assert_allclose(
                a.tcp_velocity[arm.name], b.tcp_velocity[arm.name], atol=1e-9
            )


def test_velocity_and_position_limits_bound_the_fast_solution(solvers, cell):
    fast, _ = solvers
    limit = KW["max_joint_speed_rps"]
    home = fast.configuration.data.qpos.copy()
    q = {a.name: home[fast._qadr[a.name]] for a in cell.arms}
    poses = _positions(fast, cell, q)
    # A target a metre away asks for far more than the joints may do in one tick.
    targets = {n: (p + np.array([0.0, 0.0, -1.0]), w) for n, (p, w) in poses.items()}
    result = fast.solve(targets)
    for arm in cell.arms:
        v = result.velocities[arm.name]
        assert np.abs(v).max() <= limit * (1 + 1e-9)
        assert np.abs(v).max() > 0.5 * limit  # it does move, as fast as allowed


def test_a_joint_beyond_its_range_is_a_clear_error(solvers, cell):
    fast, _ = solvers
    home = fast.configuration.data.qpos.copy()
    q = {a.name: home[fast._qadr[a.name]].copy() for a in cell.arms}
    first = cell.arms[0].name
    q[first][2] = 4.0  # the elbow's range is +-pi; the way back takes more than one tick
    poses = _positions(fast, cell, q)
    with pytest.raises(SimError, match="elbow_joint"):
        fast.solve(poses)
