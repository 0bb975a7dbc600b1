"""A plain affine `mapping.Map` (p -> A p + b) for loop tests that need a map of a chosen
steepness or handedness; the fitted methods come from `mapping.fit`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping.base import FitReport, Map


class AffineTestMap(Map):
    kind = "affine_test"

    def __init__(self, A: np.ndarray, b: np.ndarray) -> None:
        report = FitReport(
            method="affine_test",
            error_mean_m=0.0,
            error_max_m=0.0,
            errors_m=(),
            iterations=0,
            converged=True,
            fit_s=0.0,
        )
        super().__init__(
            method="affine_test", src=np.zeros((0, 3)), dst=np.zeros((0, 3)), report=report
        )
        self.A = np.asarray(A, dtype=float)
        self.b = np.asarray(b, dtype=float)

    def _position(self, P: np.ndarray) -> np.ndarray:
        return P @ self.A.T + self.b

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.A, (P.shape[0], 3, 3)).copy()

    def _params(self) -> dict[str, Any]:
        return {"A": self.A.tolist(), "b": self.b.tolist()}

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> Map:
        return cls(np.array(params["A"]), np.array(params["b"]))


def shift(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> AffineTestMap:
    return AffineTestMap(np.eye(3), np.array([dx, dy, dz]))


def scaled_about(centre: np.ndarray, gain: float) -> AffineTestMap:
    """p -> centre + gain (p - centre): gradient `gain` everywhere."""
    c = np.asarray(centre, dtype=float)
    return AffineTestMap(gain * np.eye(3), c - gain * c)


class NonFiniteBeyond(AffineTestMap):
    """The identity that turns non-finite beyond y = y_max: its positions (a map gone bad
    mid-run) or only its Jacobian (finite where it is finite: min det J = 1, so only the
    `folds` flag of admission sees it)."""

    def __init__(self, y_max: float, *, part: str = "position") -> None:
        super().__init__(np.eye(3), np.zeros(3))
        self.y_max, self.part = y_max, part

    def _position(self, P: np.ndarray) -> np.ndarray:
        out = super()._position(P)
        if self.part == "position":
            out[P[:, 1] > self.y_max] = np.nan
        return out

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        J = super()._jacobian(P)
        if self.part == "jacobian":
            J[P[:, 1] > self.y_max] = np.nan
        return J
