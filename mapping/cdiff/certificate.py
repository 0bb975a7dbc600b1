"""What a certified map proves about itself: `Certificate` and how a fit builds it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping.cdiff.swirls import as_swirls, swirl_gradient_bound
from mapping.errors import MappingError


@dataclasses.dataclass(frozen=True)
class Certificate:
    """Why a `CertifiedMap` is an orientation-preserving diffeomorphism of R^3.

    `step_lipschitz[j]` is a proven upper bound of the Lipschitz constant of step j's
    displacement over all of R^3 (each < 1); `step_lipschitz_seen[j]` the largest value the
    bound search met (so the bound is tight to `step_lipschitz[j] / step_lipschitz_seen[j]`).
    `affine_det` > 0 and `affine_singular_values` describe the affine part;
    `swirl_gradient_bounds[j]` >= sup ||J|| of swirl j (det J = 1 exactly; its inverse is the
    swirl with the opposite angle, with the same bound). The global bounds
    follow: `gradient_bound` >= sup ||J||, `det_lower_bound` <= inf det J (> 0), and
    `inverse_gradient_bound` >= sup ||J^-1||.
    """

    affine_det: float
    affine_singular_values: tuple[float, float, float]
    step_lipschitz: tuple[float, ...]
    step_lipschitz_seen: tuple[float, ...]
    gradient_bound: float
    det_lower_bound: float
    inverse_gradient_bound: float
    lipschitz_rel_tol: float
    orientation_preserving: bool = True
    swirl_gradient_bounds: tuple[float, ...] = ()

    @property
    def valid(self) -> bool:
        """The conditions of the proof hold (det > 0, every step's bound < 1)."""
        return (
            self.affine_det > 0
            and all(0 <= L < 1 for L in self.step_lipschitz)
            and all(math.isfinite(g) and g >= 1 for g in self.swirl_gradient_bounds)
            and self.det_lower_bound > 0
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["affine_singular_values"] = list(self.affine_singular_values)
        d["step_lipschitz"] = list(self.step_lipschitz)
        d["step_lipschitz_seen"] = list(self.step_lipschitz_seen)
        d["swirl_gradient_bounds"] = list(self.swirl_gradient_bounds)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Certificate:
        try:
            return cls(
                affine_det=float(d["affine_det"]),
                affine_singular_values=tuple(float(x) for x in d["affine_singular_values"]),  # type: ignore[arg-type]
                step_lipschitz=tuple(float(x) for x in d["step_lipschitz"]),
                step_lipschitz_seen=tuple(float(x) for x in d["step_lipschitz_seen"]),
                gradient_bound=float(d["gradient_bound"]),
                det_lower_bound=float(d["det_lower_bound"]),
                inverse_gradient_bound=float(d["inverse_gradient_bound"]),
                lipschitz_rel_tol=float(d["lipschitz_rel_tol"]),
                orientation_preserving=bool(d.get("orientation_preserving", True)),
                swirl_gradient_bounds=tuple(float(x) for x in d.get("swirl_gradient_bounds", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MappingError(f"d: malformed cdiff certificate ({exc})") from None


def make_certificate(
    M: np.ndarray, Sw: np.ndarray, L: np.ndarray, seen: np.ndarray, rel_tol: float
) -> Certificate:
    """The certificate of `y -> M y + b`, swirls Sw (n, 14), then steps with Lipschitz bounds
    L (S,)."""
    sv = np.linalg.svd(M, compute_uv=False)
    det = float(np.linalg.det(M))
    L = np.asarray(L, dtype=float)
    sb = [swirl_gradient_bound(sw) for sw in as_swirls(Sw)]
    gsw = float(np.prod(sb)) if sb else 1.0
    return Certificate(
        affine_det=det,
        affine_singular_values=(float(sv[0]), float(sv[1]), float(sv[2])),
        step_lipschitz=tuple(float(x) for x in L),
        step_lipschitz_seen=tuple(float(x) for x in seen),
        gradient_bound=float(sv[0] * gsw * np.prod(1.0 + L)),
        det_lower_bound=float(det * np.prod((1.0 - L) ** 3)),
        inverse_gradient_bound=(float(gsw / (sv[2] * np.prod(1.0 - L))) if sv[2] > 0 else math.inf),
        lipschitz_rel_tol=float(rel_tol),
        swirl_gradient_bounds=tuple(sb),
    )
