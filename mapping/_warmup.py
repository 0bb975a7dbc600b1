"""`mapping.warmup()`: compile (or load from numba's cache) every kernel ahead of time."""

from __future__ import annotations

import time

import numpy as np

from mapping import _kernels


def warmup() -> float:
    """Compile (or load from the on-disk cache) every kernel; returns the seconds it took.
    The server calls it at start-up so the control loop never waits for the compiler."""
    t0 = time.perf_counter()
    if not _kernels.enabled():
        return 0.0
    _warm_steps(_kernels.steps())
    _warm_gao(_kernels.gao())
    from mapping.certified import warmup as warmup_cdiff  # the default method's kernels

    warmup_cdiff()
    return time.perf_counter() - t0


def _warm_steps(k) -> None:
    z3 = np.zeros((1, 3))
    args = (
        np.zeros(1, dtype=np.int64),
        z3,
        np.ones(1),
        z3,
        z3,
        z3,
        np.zeros(1),
        z3,
        np.ones(1),
        z3,
        np.zeros(1),
    )
    twisted = np.concatenate([[1.0], np.zeros(6), np.eye(3).ravel(), [0, 0, 1]])
    for pre in (_kernels.NO_PREFIX, twisted):
        k.position_batch(z3, *args, pre)
        k.position_one(z3[0], *args, pre)
        k.jacobian_batch(z3, *args, pre)
        k.orientation_batch(z3, np.array([[1.0, 0, 0, 0]]), *args, pre)
        k.pose_one(z3[0], np.array([1.0, 0, 0, 0]), *args, pre)
    k.ta_objective(np.ones(9), np.ones((4, 3)), np.ones((4, 3)), 1e-12)
    k.ta_minimize(
        np.ones(9),
        np.zeros(9),
        2 * np.ones(9),
        np.ones((4, 3)),
        np.ones((4, 3)),
        1e-12,
        2,
        1e-10,
        1e-13,
    )


def _warm_gao(k) -> None:
    P = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    c, v0, _ = k.worst_keypoint(P, P + 0.1)
    k.cost_and_derivative(P, P + 0.1, c, v0, 0.5, 0.0, 1.0)
    k.apply_step(P, c, v0, 0.5)
