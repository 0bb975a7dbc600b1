"""Shared fixtures of the mapping tests: seeded keypoint layouts."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pytest

import mapping

if TYPE_CHECKING:
    from mapping.certified import CertifiedMap

#: Experiment 1 of the paper (Table II): right arm and left arm targets [m]
EXP1_RIGHT = np.array(
    [[0.50, 0.20, 1.20], [0.70, 0.20, 1.20], [0.70, 0.40, 1.20], [0.50, 0.40, 1.20]]
)
EXP1_LEFT = np.array(
    [[0.79, 0.48, 1.02], [0.55, 0.16, 1.22], [0.45, 0.41, 1.26], [0.68, 0.24, 1.02]]
)


def random_layout(seed: int, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(0.1, 0.6, (k, 3)), rng.uniform(0.1, 0.6, (k, 3))


def random_quats(seed: int, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed + 1000)
    a = rng.normal(size=(k, 4))
    b = rng.normal(size=(k, 4))
    return a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(
        b, axis=1, keepdims=True
    )


@pytest.fixture(scope="session")
def layout():
    return random_layout(7)


@pytest.fixture(scope="session")
def quats():
    return random_quats(7)


def swirl_map(sw: np.ndarray, X: np.ndarray, Y: np.ndarray) -> CertifiedMap:
    """A certified map made of the one swirl sw (10, 11 or 14 columns) alone (src/dst: X[:4]
    -> Y[:4])."""
    from mapping.certified import CertifiedMap

    return CertifiedMap(
        method="cdiff",
        src=X[:4],
        dst=Y[:4],
        report=mapping.FitReport("cdiff", 0.0, 0.0, (), 0, True, 0.0),
        M=np.eye(3),
        b=np.zeros(3),
        C=np.zeros((0, 4, 3)),
        W=np.zeros((0, 4, 3)),
        sigma=np.zeros(0),
        orientation=None,
        swirls=sw[None],
    )
