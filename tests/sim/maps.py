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
