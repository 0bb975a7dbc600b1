"""R-DIFF: Rotation Extended Diffeomorphism (eq. (8), Algorithm 1).

Each composition is either a DIFF translation step or an orbital rotation
`p -> o + R(k(p) theta, w) (p - o)` about the centre `o` (the keypoints' centroid by default,
`center="origin"` for the world origin), whichever lowers F_position more. The rotation step's
Jacobian determinant is `1 - 2 rho^2 k theta (p - c) . (w x (c - o))`, positive everywhere when
`rho < e^(1/2) / (sqrt(2) theta |w x (c - o)|)` (the DIFF bound with |v| replaced by the arc
length at the centre); rho is searched inside `mu` times that bound.
"""

from __future__ import annotations

import numpy as np

from mapping import validate
from mapping.diff import DEFAULT_MU, fit_algorithm1
from mapping.steps import StepMap

MIN_KEYPOINTS = 2
CENTERS = ("centroid", "origin")


def fit_rdiff(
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
    center: str = "centroid",
    beta: float | None = None,
    rho_search: str | None = None,
) -> StepMap:
    """Fit R-DIFF. Options as `fit_diff` (no `variant`: Gao et al.'s code has no rotation),
    plus `center`: the orbital rotation's centre, `"centroid"` (of the keypoints entering the
    step; default) or `"origin"` (world origin). `beta` scales the translation and the
    rotation angle alike (each bound from the full step); `rho_search` applies to both."""
    center = validate.choice("center", center, CENTERS)
    return fit_algorithm1(
        "rdiff",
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
        rotation=True,
        center=center,
        beta=beta,
        rho_search=rho_search,
    )
