"""Warm-up of the certified map's kernels."""

from __future__ import annotations

import time

import numpy as np

from mapping import _kernels
from mapping.cdiff.fit import fit_cdiff


def warmup() -> float:
    """Compile (or load from numba's on-disk cache) every cdiff kernel by fitting and
    evaluating a small map; returns the seconds it took. Call it at start-up so that the
    first fit or pose of a control loop never waits for the compiler."""
    t0 = time.perf_counter()
    if _kernels.enabled():
        src = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
        dst = src[[1, 0, 2, 3]] + 0.01
        q = np.array([[1.0, 0, 0, 0]] * 4)
        m = fit_cdiff(src, dst, q, q)
        m.pose(np.zeros(3), np.array([1.0, 0, 0, 0]))
        m.inverse_position(m.position(src))
        m.jacobian(src)
        m.orientation(src, q)
    return time.perf_counter() - t0
