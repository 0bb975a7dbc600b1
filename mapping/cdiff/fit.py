"""`fit_cdiff`: the certified map's fit (options, candidates, the certified winner, report)."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from mapping import _kernels, validate
from mapping._report import measured_report
from mapping.base import FitReport
from mapping.cdiff.map import CertifiedMap
from mapping.cdiff.search import (
    _MAX_BOXES,
    _build,
    _certified_fast,
    _estimate_points,
    _fit_orientation,
    _fit_steps,
    _gradient_estimate,
    _least_squares_affine,
    _limited,
    _rank,
    _similarity,
    _steepest_pair,
    _swap_rigid,
    _trimmed_rigid,
)
from mapping.cdiff.swirls import SWIRL_COLUMNS, _uncrossing_swirls
from mapping.errors import MappingError
from mapping.quality import lipschitz_lower_bound

MIN_KEYPOINTS = 1


#: most candidates fitted certified (in the order of their sampled ranking) before giving up
_MAX_CERTIFIED_TRIES = 3


_AFFINES = ("similarity", "rigid", "affine", "auto")


#: the kernel widths `width="auto"` tries
_AUTO_WIDTHS = (1.0, 0.5, 0.75, 1.5)


def fit_cdiff(
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None = None,
    dst_wxyz: np.ndarray | None = None,
    *,
    tol_m: float = 1e-5,
    max_iterations: int = 100,
    mu: float = 0.9,
    width: float | str = "auto",
    affine: str = "auto",
    max_gradient: float | None = None,
    orientation_width: float = 1.0,
    lipschitz_rel_tol: float = 0.25,
) -> CertifiedMap:
    """Fit the certified map (see `mapping.cdiff` and `mapping/README.md`).

    Options: `tol_m` largest keypoint error [m] at which the steps stop; `max_iterations`
    most steps; `mu` in (0, 1), the largest certified Lipschitz constant of one step;
    `width` kernel width in units of the keypoints' median nearest-neighbour distance, or
    "auto" (the lowest estimated gradient of 0.5, 0.75, 1 and 1.5); `affine` "similarity",
    "rigid", "affine" (least squares, when orientation-preserving) or "auto" (the best);
    `max_gradient` (None: no limit) the steepest map the operator accepts: if the exact map's
    estimated max gradient exceeds it, the best map under the limit is returned, with its
    residual errors and `details["limited"] = True`; `orientation_width` Psi's kernel width
    (same unit as `width`); `lipschitz_rel_tol` how tight (relative) the certified bound
    must be before a step is scaled down by it.
    """
    t0 = time.perf_counter()
    P, G, sq, dq = validate.common_inputs(src, dst, src_wxyz, dst_wxyz)
    tol_m = validate.positive("tol_m", tol_m)
    max_iterations = validate.count("max_iterations", max_iterations, minimum=1)
    mu = validate.positive("mu", mu, upper=1.0)
    if isinstance(width, str):
        validate.choice("width", width, ("auto",))
        widths = _AUTO_WIDTHS
    else:
        widths = (validate.positive("width", width),)
    affine = validate.choice("affine", affine, _AFFINES)
    limit = None if max_gradient is None else validate.positive("max_gradient", max_gradient)
    orientation_width = validate.positive("orientation_width", orientation_width)
    rel_tol = validate.positive("lipschitz_rel_tol", lipschitz_rel_tol)
    kern = _kernels.cdiff() if _kernels.enabled() else _kernels.python(_kernels.cdiff())
    affines = _affine_parts(P, G, affine)
    ori = None if sq is None else _fit_orientation(P, sq, dq, orientation_width)
    fit = _Fit(P, G, kern, mu, tol_m, max_iterations, rel_tol, ori, _estimate_points(P))
    widths = _candidate_widths(P, widths)
    cands = _candidates(P, G, affines, affine, widths)
    m, st, g_exact, name, Mb, w, tries = _certified_winner(fit, cands, len(widths))
    details: dict[str, Any] = {
        "affine": name,
        "width": w,
        "sigma_m": [float(s) for s in st.sigma],
        "gradient_estimate": g_exact,
        "lipschitz_lower_bound": lipschitz_lower_bound(P, G),
        "limited": False,
        "swirls": int(m.Sw.shape[0]),
        "candidates": len(cands),
        "certified_fits": tries,
    }
    message = ""
    if limit is not None and (g_exact > limit or not st.converged):
        m, st, _, g_lim, blend = _limited(P, G, limit, Mb, w, fit.attempt_certified)
        details.update(
            limited=True,
            blend=blend,
            gradient_estimate=g_lim,
            exact_gradient_estimate=g_exact,
            affine=name,
        )
        message = (
            f"an exact map would need a max gradient of about {g_exact:.3g} (estimated), above "
            f"max_gradient={limit:g}; returned the best map under the limit, which moves the "
            f"keypoints {blend:.0%} of the way from the affine fit to their goals"
        )
    elif not st.converged:
        i, j = _steepest_pair(P, G)
        raise MappingError(
            f"src: cdiff cannot interpolate these keypoints within {max_iterations} steps: "
            f"keypoints {i} and {j} are {np.linalg.norm(P[i] - P[j]) * 1e3:.3g} mm apart in src "
            f"but {np.linalg.norm(G[i] - G[j]) * 1e3:.3g} mm in dst, so any exact map needs a "
            f"gradient of at least {details['lipschitz_lower_bound']:.3g}; set max_gradient "
            "for the best map under a limit, or raise max_iterations"
        )
    return _finished(m, st, P, G, sq, dq, ori, tol_m, t0, message, details)


class _Fit:
    """What every candidate fit of one `fit_cdiff` call shares: keypoints, kernels, options,
    the orientation part and the gradient-estimate points."""

    def __init__(self, P, G, kern, mu, tol_m, max_iterations, rel_tol, ori, X) -> None:
        self.P, self.G, self.kern = P, G, kern
        self.mu, self.tol_m, self.max_iterations, self.rel_tol = mu, tol_m, max_iterations, rel_tol
        self.ori, self.X = ori, X
        self.blank = FitReport("cdiff", 0.0, 0.0, (), 0, False, 0.0)

    def certified(self, Q: np.ndarray, W: np.ndarray, sigma: float) -> tuple[float, float]:
        """A step's certified Lipschitz bound (branch and bound) and the largest value seen."""
        upper, seen, _ = self.kern.lipschitz_bound(Q, W, sigma, self.rel_tol, self.mu, _MAX_BOXES)
        # sum_i |W_i| max|grad phi| is always valid: the fallback when the search ran out
        crude = float(np.sqrt((W**2).sum(1)).sum()) * math.exp(-0.5) / sigma * (1 + 1e-12)
        return min(upper, crude), seen

    def sampled(self, Q: np.ndarray, W: np.ndarray, sigma: float) -> tuple[float, float]:
        """A step's sampled Lipschitz estimate (fast; for ranking only)."""
        v = self.kern.lipschitz_sample(Q, W, sigma)
        return v, v

    def attempt(self, goal: np.ndarray, Mb: tuple[np.ndarray, ...], w: float, certify: bool):
        """One candidate's steps towards `goal`: (map, steps, gradient estimate)."""
        st = None
        if certify and _kernels.enabled():
            st = _certified_fast(
                self.kern,
                self.P,
                goal,
                Mb,
                w,
                mu=self.mu,
                tol_m=self.tol_m,
                max_iterations=self.max_iterations,
                rel_tol=self.rel_tol,
            )
        if st is None:
            st = _fit_steps(
                self.P,
                goal,
                *Mb,
                width=w,
                mu=self.mu,
                tol_m=self.tol_m,
                max_iterations=self.max_iterations,
                bound=self.certified if certify else self.sampled,
                chol=self.kern.chol_solve,
            )
        m = _build(self.P, self.G, st, self.rel_tol, self.blank, self.ori)
        return m, st, _gradient_estimate(m, self.X)

    def attempt_certified(self, goal: np.ndarray, Mb: tuple[np.ndarray, ...], w: float):
        return self.attempt(goal, Mb, w, True)

    def attempt_sampled(self, Mb: tuple[np.ndarray, ...], w: float):
        return self.attempt(self.G, Mb, w, False)


def _affine_parts(P: np.ndarray, G: np.ndarray, affine: str) -> list[tuple[str, Any]]:
    affines: list[tuple[str, tuple[np.ndarray, np.ndarray]]] = []
    if affine in ("similarity", "auto"):
        affines.append(("similarity", _similarity(P, G, scale=True)))
    if affine in ("rigid", "auto") and P.shape[0] >= 2:
        affines.append(("rigid", _similarity(P, G, scale=False)))
    if affine in ("affine", "auto"):
        ls = _least_squares_affine(P, G)
        if ls is not None:
            affines.append(("affine", ls))
        elif affine == "affine":
            affines.append(("similarity", _similarity(P, G, scale=True)))
    if not affines:
        affines.append(("rigid", _similarity(P, G, scale=False)))
    return affines


def _candidate_widths(P: np.ndarray, widths: tuple[float, ...]) -> tuple[float, ...]:
    if P.shape[0] < 3:
        return widths[:1]
    if P.shape[0] > 10 and len(widths) > 1:
        # many keypoints: wide kernels are ill-conditioned and never won in the benchmarks
        return tuple(w for w in widths if w <= 1.0)
    return widths


def _candidates(P, G, affines, affine, widths) -> list[tuple[str, Any, float]]:
    """(frame name, (M, b, swirls), width) for every frame and width."""
    affines = list(affines)
    swap = _swap_rigid(P, G) if affine == "auto" else None
    if swap is not None:
        # two keypoints look swapped: the rigid motion of that hypothesis, whose first swirl
        # undoes the swap
        affines.append(("swap", swap[:2]))
    elif P.shape[0] >= 5 and affine == "auto":
        # a trimmed rigid fit (without the two keypoints that fit worst, e.g. a swapped pair)
        # lets the swirl undo the swap alone instead of a least-squares compromise
        affines.append(("trimmed", _trimmed_rigid(P, G)))
    # frames: the affine part, with or without the uncrossing swirls (the trimmed and the swap
    # frames only with them), each fitted with every width
    frames = []
    for name, (M0, b0) in affines:
        first = swap[2:] if name == "swap" and swap is not None else None
        Sw = _uncrossing_swirls(P @ M0.T + b0, G, first=first) if P.shape[0] >= 3 else None
        if name not in ("trimmed", "swap"):
            frames.append((name, (M0, b0, np.zeros((0, SWIRL_COLUMNS)))))
        if Sw is not None and Sw.shape[0]:
            frames.append((name + "+swirl", (M0, b0, Sw)))
    return [(name, Mb, w) for name, Mb in frames for w in widths]


def _ranking(fit: _Fit, cands, n_widths: int, keep: int) -> list[int]:
    if len(cands) == 1:
        return [0]
    return _rank(
        cands,
        n_widths,
        fit.P,
        fit.G,
        fit.attempt_sampled,
        fit.kern,
        mu=fit.mu,
        tol_m=fit.tol_m,
        max_iterations=fit.max_iterations,
        X=fit.X,
        keep=keep,
    )


def _certified_winner(fit: _Fit, cands, n_widths: int):
    """Rank the candidates with sampled step bounds (fast), then fit the best one certified;
    ranked first for the winner only (what cannot win is abandoned early), and again for the
    runners-up only if the winner's certified fit does not converge (rare).
    Returns (map, steps, gradient estimate, frame name, frame, width, certified fits)."""
    order = _ranking(fit, cands, n_widths, 1)
    best = None
    tries = 0
    tried: set[int] = set()
    for k in range(_MAX_CERTIFIED_TRIES):
        if k == 1:
            order = _ranking(fit, cands, n_widths, _MAX_CERTIFIED_TRIES)
        if k >= len(order):
            break
        i = order[k]
        if i in tried:
            continue
        tried.add(i)
        name, Mb, w = cands[i]
        tries += 1
        m, st, g_exact = fit.attempt_certified(fit.G, Mb, w)
        if best is None or (not st.converged, g_exact) < (not best[1].converged, best[2]):
            best = (m, st, g_exact, name, Mb, w)
        if st.converged:
            break
    assert best is not None
    return (*best, tries)


def _finished(m, st, P, G, sq, dq, ori, tol_m, t0, message, details) -> CertifiedMap:
    """The report (measured on the map) and the returned map."""
    rep = measured_report(
        m,
        "cdiff",
        G,
        sq,
        dq,
        iterations=m.n_steps,
        converged=st.converged and not details["limited"],
        tol_m=math.inf,
        tol_rad=None,
        t0=t0,
        message=message,
        details=details,
    )
    if rep.error_max_m > tol_m * 1.000001 and not details["limited"]:
        rep = dataclasses.replace(rep, converged=False)
    rep = dataclasses.replace(rep, certificate=m.certificate, fit_s=time.perf_counter() - t0)
    out = CertifiedMap(
        method="cdiff",
        src=P,
        dst=G,
        report=rep,
        M=m.M,
        b=m.b,
        C=m.C,
        W=m.W,
        sigma=m.sigma,
        orientation=ori,
        swirls=m.Sw,
    )
    if not np.isfinite(out._position(P)).all():
        raise MappingError("src: cdiff produced a non-finite map (degenerate keypoints)")
    return out
