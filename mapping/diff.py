"""DIFF: the conventional diffeomorphism of Gao et al. (eqs. (2)-(5), Algorithm 1 without the
orbital rotation)."""

from __future__ import annotations

import time

import numpy as np

from mapping import validate
from mapping._compose import compose
from mapping._report import step_map_report
from mapping.steps import StepMap

MIN_KEYPOINTS = 1

#: Safety factor of the diffeomorphism bound (Gao et al.'s code uses 0.6; the paper gives none).
DEFAULT_MU = 0.6


STOP_ON = ("mean", "max")


def check_common_options(tol_m, max_iterations, mu, tol_rad, backtrack, stop_on) -> tuple:
    return (
        validate.positive("tol_m", tol_m),
        validate.count("max_iterations", max_iterations, minimum=0),
        validate.positive("mu", mu, upper=1.0),
        validate.positive("tol_rad", tol_rad),
        validate.flag("backtrack", backtrack),
        validate.choice("stop_on", stop_on, STOP_ON),
    )


def fit_diff(
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None,
    dst_wxyz: np.ndarray | None,
    *,
    tol_m: float = 0.005,
    max_iterations: int = 100,
    mu: float = DEFAULT_MU,
    tol_rad: float = 0.01,
    backtrack: bool = True,
    stop_on: str = "max",
) -> StepMap:
    """Fit DIFF.

    Options: `tol_m` [m] stop when every keypoint is within it (`stop_on="max"`, the default)
    or, as the paper does, when eq. (F_position), the mean keypoint error, is (`"mean"`);
    `max_iterations` the most RBF compositions (J_max); `mu` in (0, 1) the safety factor of
    the bound `rho < mu e^(1/2) / (sqrt(2) |v|)` (each step has det J >= 1 - mu); `tol_rad`
    [rad] orientation stopping tolerance on the mean rotation angle error; `backtrack` halve v
    when no admissible step lowers the error (False: apply the F-minimising admissible step
    anyway, as Algorithm 1 reads, so the error may grow).
    """
    return fit_algorithm1(
        "diff",
        src,
        dst,
        src_wxyz,
        dst_wxyz,
        tol_m=tol_m,
        max_iterations=max_iterations,
        mu=mu,
        tol_rad=tol_rad,
        backtrack=backtrack,
        stop_on=stop_on,
        rotation=False,
    )


def fit_algorithm1(
    method: str,
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None,
    dst_wxyz: np.ndarray | None,
    *,
    tol_m: float,
    max_iterations: int,
    mu: float,
    tol_rad: float,
    backtrack: bool,
    stop_on: str,
    rotation: bool,
    center: str = "centroid",
) -> StepMap:
    """Algorithm 1 from the keypoints themselves: DIFF (`rotation=False`) or R-DIFF."""
    t0 = time.perf_counter()
    tol_m, max_iterations, mu, tol_rad, backtrack, stop_on = check_common_options(
        tol_m, max_iterations, mu, tol_rad, backtrack, stop_on
    )
    res = compose(
        src,
        dst,
        src_wxyz,
        dst_wxyz,
        tol_m=tol_m,
        max_iterations=max_iterations,
        mu=mu,
        rotation=rotation,
        center=center,
        tol_rad=tol_rad,
        backtrack=backtrack,
        stop_on=stop_on,
    )
    m = StepMap(
        method=method,
        src=src,
        dst=dst,
        report=None,
        steps=res.steps,
        has_orientation=src_wxyz is not None,
    )
    details = {"mu": mu, "stop_on": stop_on, "backtracked_steps": res.n_backtracked}
    if rotation:
        details |= {"center": center, "rotation_steps": res.n_rotation}
    m.report = step_map_report(
        m, method, res, dst, src_wxyz, dst_wxyz, tol_m, tol_rad, t0, details=details
    )
    return m
