"""Building a `FitReport` from the fitted map itself (errors measured, not bookkept)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mapping import quat
from mapping.base import FitReport, Map
from mapping.errors import MappingError


def measured_report(
    m: Map,
    method: str,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None,
    dst_wxyz: np.ndarray | None,
    *,
    iterations: int,
    converged: bool | None,
    tol_m: float,
    tol_rad: float | None,
    t0: float,
    orientation_iterations: int = 0,
    message: str = "",
    details: dict[str, Any] | None = None,
) -> FitReport:
    """Errors of the map at its keypoints; `converged=None` means "within the tolerances"."""
    # the numpy reference where a map has one: the same values to 1e-12, and a first fit in a
    # process does not wait for the kernels' compiler
    P = getattr(m, "_position_numpy", m._position)(m.src)
    if not np.isfinite(P).all():
        raise MappingError(
            f"src: method {method!r} produced NaN at the keypoints (degenerate input)"
        )
    err = np.linalg.norm(P - dst, axis=1)
    o_mean = o_max = None
    o_err = None
    if src_wxyz is not None:
        Q = getattr(m, "_orientation_numpy", m._orientation)(m.src, src_wxyz)
        oe = quat.angle_between(Q, dst_wxyz)
        o_err = tuple(float(x) for x in oe)
        o_mean, o_max = float(oe.mean()), float(oe.max())
    within = float(err.mean()) < tol_m and (o_mean is None or tol_rad is None or o_mean < tol_rad)
    return FitReport(
        method=method,
        error_mean_m=float(err.mean()),
        error_max_m=float(err.max()),
        errors_m=tuple(float(x) for x in err),
        iterations=int(iterations),
        converged=within if converged is None else bool(converged and within),
        fit_s=time.perf_counter() - t0,
        orientation_error_mean_rad=o_mean,
        orientation_error_max_rad=o_max,
        orientation_errors_rad=o_err,
        orientation_iterations=int(orientation_iterations),
        message=message,
        details=dict(details or {}),
    )


def step_map_report(m, method, res, dst, src_wxyz, dst_wxyz, tol_m, tol_rad, t0, details):
    return measured_report(
        m,
        method,
        dst,
        src_wxyz,
        dst_wxyz,
        iterations=m.steps.n_position,
        converged=res.converged,
        tol_m=tol_m,
        tol_rad=tol_rad,
        t0=t0,
        orientation_iterations=m.steps.n_orientation,
        message=res.message,
        details={**details, "error_history_m": [float(x) for x in res.history_m]},
    )
