"""DIFF: the conventional diffeomorphism of Gao et al. (eqs. (2)-(5), Algorithm 1 without the
orbital rotation)."""

from __future__ import annotations

import time

import numpy as np

from mapping import validate
from mapping._compose import compose
from mapping._report import step_map_report
from mapping.errors import MappingError
from mapping.gao import GAO_BETA, fit_gao
from mapping.steps import StepMap

MIN_KEYPOINTS = 1

#: Safety factor of the diffeomorphism bound (Gao et al.'s code uses 0.6; the paper gives none).
DEFAULT_MU = 0.6


STOP_ON = ("mean", "max")
RHO_SEARCHES = ("grid", "lbfgsb")
VARIANTS = ("replica", "gao")


def check_common_options(tol_m, max_iterations, mu, tol_rad, backtrack, stop_on) -> tuple:
    return (
        validate.positive("tol_m", tol_m),
        validate.count("max_iterations", max_iterations, minimum=0),
        validate.positive("mu", mu, upper=1.0),
        validate.positive("tol_rad", tol_rad),
        validate.flag("backtrack", backtrack),
        validate.choice("stop_on", stop_on, STOP_ON),
    )


def check_step_options(beta, rho_search, *, default_beta: float = 1.0) -> tuple[float, str]:
    """`beta` in (0, 1] (None: `default_beta`) and `rho_search` (None: "grid")."""
    beta = (
        default_beta if beta is None else validate.positive("beta", beta, upper=1.0, inclusive=True)
    )
    rho_search = (
        "grid" if rho_search is None else validate.choice("rho_search", rho_search, RHO_SEARCHES)
    )
    return beta, rho_search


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
    backtrack: bool | None = None,
    stop_on: str | None = None,
    beta: float | None = None,
    rho_search: str | None = None,
    variant: str = "replica",
) -> StepMap:
    """Fit DIFF.

    Options: `tol_m` [m] stop when every keypoint is within it (`stop_on="max"`, the default)
    or, as the paper does, when eq. (F_position), the mean keypoint error, is (`"mean"`);
    `max_iterations` the most RBF compositions (J_max); `mu` in (0, 1) the safety factor of
    the bound `rho < mu e^(1/2) / (sqrt(2) |v|)` (each step has det J >= 1 - mu); `tol_rad`
    [rad] orientation stopping tolerance on the mean rotation angle error; `backtrack` halve v
    when no admissible step lowers the error (False: apply the F-minimising admissible step
    anyway, as Algorithm 1 reads, so the error may grow; default True); `beta` in (0, 1] the
    share of v each step moves (its bound still from the full |v|; default 1); `rho_search`
    `"grid"` (default) or `"lbfgsb"` (scipy's L-BFGS-B from bound / 10, as Gao et al.'s code).
    `variant="gao"` runs Gao et al.'s code instead (`mapping.gao`): beta 0.9, L-BFGS-B, always
    `max_iterations` steps, their orientation step; `backtrack`, `stop_on` and `rho_search`
    are then fixed and must be left unset.
    """
    variant = validate.choice("variant", variant, VARIANTS)
    common = {"tol_m": tol_m, "max_iterations": max_iterations, "mu": mu, "tol_rad": tol_rad}
    if variant == "gao":
        _check_gao_leaves_unset(backtrack, stop_on, rho_search)
        tol_m, max_iterations, mu, tol_rad, _, _ = check_common_options(
            tol_m, max_iterations, mu, tol_rad, False, "mean"
        )
        beta, _ = check_step_options(beta, None, default_beta=GAO_BETA)
        common = {"tol_m": tol_m, "max_iterations": max_iterations, "mu": mu, "tol_rad": tol_rad}
        return fit_gao("diff", src, dst, src_wxyz, dst_wxyz, beta=beta, **common)
    return fit_algorithm1(
        "diff",
        src,
        dst,
        src_wxyz,
        dst_wxyz,
        backtrack=True if backtrack is None else backtrack,
        stop_on="max" if stop_on is None else stop_on,
        beta=beta,
        rho_search=rho_search,
        rotation=False,
        **common,
    )


def _check_gao_leaves_unset(backtrack, stop_on, rho_search) -> None:
    if backtrack is not None:
        raise MappingError(
            "backtrack: variant 'gao' always applies its step (never backtracks); leave it unset"
        )
    if stop_on is not None:
        raise MappingError(
            "stop_on: variant 'gao' always takes max_iterations steps; leave it unset "
            "(report.details['steps_to_mean_tol'] gives the step the mean rule is met)"
        )
    if rho_search is not None and rho_search != "lbfgsb":
        raise MappingError(
            f"rho_search: variant 'gao' searches rho with 'lbfgsb', got {rho_search!r}"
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
    beta: float | None = None,
    rho_search: str | None = None,
) -> StepMap:
    """Algorithm 1 from the keypoints themselves: DIFF (`rotation=False`) or R-DIFF."""
    t0 = time.perf_counter()
    tol_m, max_iterations, mu, tol_rad, backtrack, stop_on = check_common_options(
        tol_m, max_iterations, mu, tol_rad, backtrack, stop_on
    )
    beta, rho_search = check_step_options(beta, rho_search)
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
        beta=beta,
        rho_search=rho_search,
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
    if beta != 1.0 or rho_search != "grid":
        details |= {"beta": beta, "rho_search": rho_search}
    if rotation:
        details |= {"center": center, "rotation_steps": res.n_rotation}
    m.report = step_map_report(
        m, method, res, dst, src_wxyz, dst_wxyz, tol_m, tol_rad, t0, details=details
    )
    return m
