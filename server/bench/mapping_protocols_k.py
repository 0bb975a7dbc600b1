"""Benchmark protocols with many keypoints: `kperturbed` and `kswap` (issue 9).

- `kperturbed`: K = 8, 16 and 32 primary keypoints uniform in [0.1, 0.6]^3 (at least 4 cm
  apart, like objects on a table); the follower's keypoints are a rigid motion of the primary
  ones (rotation of up to 30 degrees about a random axis through the workspace centre, shift
  of up to 5 cm) plus an independent perturbation of 2-5 cm in a random direction per keypoint
  (a cell re-arranged by hand).
- `kswap`: K = 6..12 keypoints as above (at least 5 cm apart), the follower a rigid motion
  plus 1 cm of noise, and two random keypoints swapped (the twist's raison d'etre).

The gradient is measured on the grid [0.1, 0.6]^3 at 0.02 m in the primary workspace, as in
Simulation 2. Every environment comes from `np.random.default_rng(seed)`: the same seed gives
the same environments.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

LO_M = 0.1
HI_M = 0.6
SPACING_M = 0.02


@dataclasses.dataclass(frozen=True)
class Environment:
    """One environment of a protocol: keypoints (K, 3) [m] and the gradient grid's box."""

    name: str
    src: np.ndarray
    dst: np.ndarray
    lo: tuple[float, float, float] = (LO_M, LO_M, LO_M)
    hi: tuple[float, float, float] = (HI_M, HI_M, HI_M)
    spacing_m: float = SPACING_M
    src_wxyz: np.ndarray | None = None
    dst_wxyz: np.ndarray | None = None


def _separated(rng: np.random.Generator, K: int, min_sep_m: float) -> np.ndarray:
    """K points uniform in [LO, HI]^3, pairwise at least min_sep_m apart (rejection)."""
    pts: list[np.ndarray] = []
    for _ in range(100_000):
        p = rng.uniform(LO_M, HI_M, 3)
        if all(np.linalg.norm(p - q) >= min_sep_m for q in pts):
            pts.append(p)
            if len(pts) == K:
                return np.array(pts)
    raise RuntimeError(f"could not place {K} keypoints {min_sep_m} m apart")  # pragma: no cover


def _rotation(rng: np.random.Generator, max_angle_rad: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-max_angle_rad, max_angle_rad)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * (Kx @ Kx)


def _rigid(rng: np.random.Generator, src: np.ndarray) -> np.ndarray:
    R = _rotation(rng, math.radians(30.0))
    c = np.full(3, 0.5 * (LO_M + HI_M))
    return (src - c) @ R.T + c + rng.uniform(-0.05, 0.05, 3)


def kperturbed(seed: int = 0, n: int = 20, ks: tuple[int, ...] = (8, 16, 32)) -> list[Environment]:
    """K = 8, 16, 32 keypoints, a rigid motion plus 2-5 cm per keypoint (n per K)."""
    rng = np.random.default_rng(seed)
    out = []
    for K in ks:
        for i in range(n):
            src = _separated(rng, K, 0.04)
            d = rng.normal(size=(K, 3))
            d *= rng.uniform(0.02, 0.05, (K, 1)) / np.linalg.norm(d, axis=1, keepdims=True)
            out.append(Environment(f"K{K}-{i}", src, _rigid(rng, src) + d))
    return out


def kswap(
    seed: int = 0, n: int = 10, ks: tuple[int, ...] = tuple(range(6, 13))
) -> list[Environment]:
    """K = 6..12 keypoints, a rigid motion plus 1 cm noise, two keypoints swapped (n per K)."""
    rng = np.random.default_rng(seed)
    out = []
    for K in ks:
        for i in range(n):
            src = _separated(rng, K, 0.05)
            dst = _rigid(rng, src) + rng.normal(0.0, 0.01 / math.sqrt(3), (K, 3))
            a, b = rng.choice(K, size=2, replace=False)
            dst[[a, b]] = dst[[b, a]]
            out.append(Environment(f"K{K}-{i}-swap{a}-{b}", src, dst))
    return out


#: protocol name -> function(seed) -> environments (`server.bench.mapping_protocols` wraps
#: each in its `Protocol`, with the docstring's first line as the description)
PROTOCOLS = {"kperturbed": kperturbed, "kswap": kswap}
#: no published numbers for these protocols
PAPER: dict[str, dict[str, dict[str, float]]] = {}
