"""Compiled evaluation of step maps, loaded lazily.

`mapping._kernels_impl` (numba, `cache=True`) is imported on the first call that needs it, not
when `mapping` is imported; `warmup()` compiles everything ahead of time (the server calls it
at start-up so the control loop never waits for the compiler). `REPLICA_MAPPING_NUMBA=0`, or
`set_enabled(False)`, selects the numpy reference paths instead (also used if numba is
missing).
"""

from __future__ import annotations

import os
from types import ModuleType

import numpy as np

NO_PREFIX = np.zeros(0)

_impl: ModuleType | None = None
_enabled: bool | None = None


def enabled() -> bool:
    global _enabled
    if _enabled is None:
        if os.environ.get("REPLICA_MAPPING_NUMBA", "1").strip().lower() in ("0", "false", "no"):
            _enabled = False
        else:
            try:
                import numba  # noqa: F401
            except ImportError:  # pragma: no cover - numba is a dependency
                _enabled = False
            else:
                _enabled = True
    return _enabled


def set_enabled(flag: bool) -> None:
    """Switch between the compiled kernels (True) and the numpy reference (False)."""
    global _enabled
    _enabled = bool(flag)


def impl() -> ModuleType:
    global _impl
    if _impl is None:
        from mapping import _kernels_impl

        _impl = _kernels_impl
    return _impl


def position_batch(*args):
    return impl().position_batch(*args)


def position_one(*args):
    return impl().position_one(*args)


def jacobian_batch(*args):
    return impl().jacobian_batch(*args)


def orientation_batch(*args):
    return impl().orientation_batch(*args)


def pose_one(*args):
    return impl().pose_one(*args)


def ta_objective(A, W, G, eps2):
    return impl().ta_objective(A, W, G, eps2)


def ta_minimize(*args):
    return impl().ta_minimize(*args)


def warmup() -> float:
    """Compile (or load from the on-disk cache) every kernel; returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    if not enabled():
        return 0.0
    k = impl()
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
    for pre in (NO_PREFIX, np.concatenate([[1.0], np.zeros(6), np.eye(3).ravel(), [0, 0, 1]])):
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
    g = gao()
    P = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    c, v0, _ = g.worst_keypoint(P, P + 0.1)
    g.cost_and_derivative(P, P + 0.1, c, v0, 0.5, 0.0, 1.0)
    g.apply_step(P, c, v0, 0.5)
    from mapping.certified import warmup as warmup_cdiff  # the default method's kernels

    warmup_cdiff()
    return time.perf_counter() - t0


def gao():
    """The compiled pieces of `variant="gao"` (mapping._kernels_gao)."""
    from mapping import _kernels_gao

    return _kernels_gao
