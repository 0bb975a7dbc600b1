"""`quality`: the paper's maximum gradient and the fold check over a grid of the workspace."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mapping.base import Map
from mapping.errors import MappingError

#: the most grid points `quality` evaluates (guards against a tiny spacing)
MAX_POINTS = 4_000_000
_CHUNK = 65_536


@dataclasses.dataclass(frozen=True)
class Quality:
    """Jacobian statistics over a grid.

    `max_gradient`: the largest spectral norm of the Jacobian (the paper's metric);
    `min_det` / `max_det`: extreme Jacobian determinants; `folds`: the determinant is not of one
    strict sign over the grid (for an orientation-preserving map: `min_det <= 0`), so the map is
    no diffeomorphism there; `orientation_reversing`: `det < 0` everywhere (a mirror image, e.g.
    a reflection: a diffeomorphism, but it reverses handedness); `lipschitz_lower_bound`:
    `max_ij |g_i - g_j| / |p_i - p_j|` over the map's keypoints, a lower bound on the max gradient
    of any map that hits them; `gradient_ratio = max_gradient / lipschitz_lower_bound`
    (NaN with fewer than two keypoints); `n_points` grid points; `non_finite` points whose
    Jacobian had NaN or inf (counted as folds).
    """

    max_gradient: float
    mean_gradient: float
    min_det: float
    max_det: float
    folds: bool
    orientation_reversing: bool
    lipschitz_lower_bound: float
    gradient_ratio: float
    n_points: int
    non_finite: int
    argmax_gradient: tuple[float, float, float]
    argmin_det: tuple[float, float, float]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _bound(name: str, v: Any) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy()
    except (TypeError, ValueError):
        raise MappingError(f"{name}: expected a number or a (3,) array, got {v!r}") from None
    if not np.isfinite(arr).all():
        raise MappingError(f"{name}: NaN or inf")
    return arr


def grid(lo: Any, hi: Any, spacing: float = 0.02) -> np.ndarray:
    """Grid points (N, 3) from lo to hi inclusive (per axis) at `spacing` [m]."""
    lo_a, hi_a = _bound("lo", lo), _bound("hi", hi)
    if not (np.isfinite(spacing) and spacing > 0):
        raise MappingError(f"spacing: expected a finite number > 0, got {spacing!r}")
    if (hi_a < lo_a).any():
        raise MappingError(f"hi: {hi_a.tolist()} is below lo {lo_a.tolist()} on some axis")
    counts = np.floor((hi_a - lo_a) / spacing + 1e-9).astype(int) + 1
    n = int(np.prod(counts))
    if n > MAX_POINTS:
        raise MappingError(f"spacing: {n} grid points exceed the limit of {MAX_POINTS}")
    axes = [lo_a[i] + spacing * np.arange(counts[i]) for i in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


def lipschitz_lower_bound(src: np.ndarray, dst: np.ndarray) -> float:
    """`max_ij |g_i - g_j| / |p_i - p_j|` (0 with fewer than two keypoints)."""
    if src.shape[0] < 2:
        return 0.0
    dp = np.linalg.norm(src[:, None] - src[None], axis=-1)
    dg = np.linalg.norm(dst[:, None] - dst[None], axis=-1)
    iu = np.triu_indices(src.shape[0], 1)
    return float(np.max(dg[iu] / dp[iu]))


#: a Jacobian whose smallest singular value is below this share of its largest is singular
#: (its determinant counts as 0: the map collapses a direction there)
SINGULAR_RATIO = 1e-12


def jacobian_stats(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spectral norms and determinants of Jacobians (N, 3, 3); numerically singular
    Jacobians (`s_min <= SINGULAR_RATIO s_max`) get determinant 0."""
    finite = np.isfinite(J).all(axis=(1, 2))
    Jf = np.where(finite[:, None, None], J, 0.0)
    sv = np.linalg.svd(Jf, compute_uv=False)
    norms = sv[:, 0].copy()
    dets = np.linalg.det(Jf)
    dets[sv[:, 2] <= SINGULAR_RATIO * sv[:, 0]] = 0.0
    norms[~finite] = np.nan
    dets[~finite] = np.nan
    return norms, dets


def quality(m: Map, lo: Any, hi: Any, spacing: float = 0.02) -> Quality:
    """Jacobian statistics of map `m` over the grid from `lo` to `hi` at `spacing` [m]."""
    if not isinstance(m, Map):
        raise MappingError(f"map: expected a mapping.Map, got {type(m).__name__}")
    pts = grid(lo, hi, spacing)
    norms = np.empty(pts.shape[0])
    dets = np.empty(pts.shape[0])
    for i in range(0, pts.shape[0], _CHUNK):
        n, d = jacobian_stats(m._jacobian(pts[i : i + _CHUNK]))
        norms[i : i + _CHUNK] = n
        dets[i : i + _CHUNK] = d
    bad = ~(np.isfinite(norms) & np.isfinite(dets))
    n_bad = int(bad.sum())
    if n_bad == pts.shape[0]:
        nan = math.nan
        lb = lipschitz_lower_bound(m.src, m.dst)
        return Quality(
            nan,
            nan,
            nan,
            nan,
            True,
            False,
            lb,
            nan,
            int(pts.shape[0]),
            n_bad,
            (nan,) * 3,
            (nan,) * 3,
        )
    ng = np.where(bad, -np.inf, norms)
    dmin = np.where(bad, np.inf, dets)
    dmax = np.where(bad, -np.inf, dets)
    i_g = int(np.argmax(ng))
    i_d = int(np.argmin(dmin))
    min_det = float(dmin[i_d])
    max_det = float(dmax.max())
    reversing = max_det < 0
    folds = n_bad > 0 or (max_det >= 0 and min_det <= 0) or (not reversing and min_det <= 0)
    lb = lipschitz_lower_bound(m.src, m.dst)
    mg = float(ng[i_g])
    return Quality(
        max_gradient=mg,
        mean_gradient=float(np.mean(norms[~bad])),
        min_det=min_det,
        max_det=max_det,
        folds=bool(folds),
        orientation_reversing=bool(reversing and n_bad == 0),
        lipschitz_lower_bound=lb,
        gradient_ratio=mg / lb if lb > 0 else math.nan,
        n_points=int(pts.shape[0]),
        non_finite=n_bad,
        argmax_gradient=tuple(float(x) for x in pts[i_g]),
        argmin_det=tuple(float(x) for x in pts[i_d]),
    )
