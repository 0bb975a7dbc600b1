"""scipy's L-BFGS-B on one bounded variable, as Gao et al.'s code uses it for rho.

`lbfgsb_scalar` runs scipy's own routine the way `scipy.optimize.minimize(method="L-BFGS-B")`
runs it, minus `minimize`'s per-call set-up; `forward_step` is the step of scipy's "2-point"
derivative that `minimize` takes when no gradient is given.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize

try:  # scipy's L-BFGS-B routine itself (private; see lbfgsb_scalar for the fallback)
    from scipy.optimize._lbfgsb import setulb as _setulb
except ImportError:  # pragma: no cover - depends on the scipy version
    _setulb = None


def forward_step(x: float, lo: float, hi: float) -> float:
    """scipy's "2-point" step for x in [lo, hi]: 1e-8, backwards where it would leave."""
    h = 1e-8
    if (x + h) - x == 0.0:
        h = 1.4901161193847656e-08 * (1.0 if x >= 0 else -1.0) * max(1.0, abs(x))
    if x + h < lo or x + h > hi:
        lower, upper = x - lo, hi - x
        if abs(h) <= max(lower, upper):
            h = -h
        elif upper >= lower:
            h = upper
        else:
            h = -lower
    return h


def lbfgsb_scalar(fg: Callable[[float], tuple[float, float]], x0: float, lo: float, hi: float):
    """scipy's L-BFGS-B on one variable in [lo, hi] from x0, with `fg(x) -> (f, df/dx)`.

    Drives scipy's own routine (`_lbfgsb.setulb`) the way `scipy.optimize.minimize` does with
    its defaults (m 10, factr 1e7, pgtol 1e-5, maxls 20), without the per-call set-up of
    `minimize`; where that private routine is not there (another scipy), `minimize` itself
    runs with the same `fg` (the same iterates, slower)."""
    x = np.array([min(max(float(x0), lo), hi)])
    if _setulb is None:
        res = minimize(
            lambda z: (lambda f, g: (f, np.array([g])))(*fg(float(z[0]))),
            x,
            jac=True,
            bounds=[(lo, hi)],
            method="L-BFGS-B",
        )
        return float(res.x[0])
    m = 10
    low = np.array([lo])
    up = np.array([hi])
    nbd = np.array([2], dtype=np.int32)
    f = 0.0
    g = np.zeros(1)
    wa = np.zeros(2 * m + 5 + 11 * m * m + 8 * m)
    iwa = np.zeros(3, dtype=np.int32)
    task = np.zeros(2, dtype=np.int32)
    ln_task = np.zeros(2, dtype=np.int32)
    lsave = np.zeros(4, dtype=np.int32)
    isave = np.zeros(44, dtype=np.int32)
    dsave = np.zeros(29)
    factr = 2.2204460492503131e-09 / np.finfo(float).eps
    iterations = evaluations = 0
    while True:
        _setulb(
            m, x, low, up, nbd, f, g, factr, 1e-5, wa, iwa, task, lsave, isave, dsave, 20, ln_task
        )
        if task[0] == 3:  # evaluate f and g at x
            f, g1 = fg(float(x[0]))
            g = np.array([g1])
            evaluations += 2
        elif task[0] == 1:  # a new iterate
            iterations += 1
            if iterations >= 15000:
                task[0], task[1] = 5, 504
            elif evaluations > 15000:
                task[0], task[1] = 5, 502
        else:
            return float(x[0])


_blas_controller = None


def one_blas_thread():
    """A scope with one BLAS thread: scipy's L-BFGS-B calls BLAS on 1x1 problems, and waking
    OpenBLAS's threads for them costs ~0.5 ms a call on a busy machine (~30x the work)."""
    global _blas_controller
    if _blas_controller is None:
        from threadpoolctl import ThreadpoolController

        _blas_controller = ThreadpoolController()
    return _blas_controller.limit(limits=1, user_api="blas")
