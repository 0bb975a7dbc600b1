"""The warped lattice: the image of a regular grid of the primary workspace through a map.

Each grid edge is cut into pieces so the image can bend; each piece is coloured by the
local gradient of the map (largest singular value of its Jacobian at the piece's source
midpoint), green where the map barely stretches, through yellow, to red at `gradient_cap`,
so the operator sees where the map is steep before driving there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from web.errors import UIError
from web.ports import MapLike


@dataclass(frozen=True)
class Lattice:
    """segments: (M, 2, 3) [m] in the follower's workspace frame; gradient: (M,);
    colors: (M, 2, 3) uint8; max_gradient: largest sampled gradient."""

    segments: np.ndarray
    gradient: np.ndarray
    colors: np.ndarray
    max_gradient: float


def grid_axes(lo: np.ndarray, hi: np.ndarray, spacing_m: float) -> list[np.ndarray]:
    """Per-axis node coordinates covering [lo, hi] with at most `spacing_m` between nodes."""
    axes = []
    for a, b in zip(lo, hi, strict=False):
        n = max(2, math.ceil((b - a) / spacing_m - 1e-9) + 1)
        axes.append(np.linspace(a, b, n))
    return axes


def grid_segments(
    lo: np.ndarray | tuple[float, float, float],
    hi: np.ndarray | tuple[float, float, float],
    spacing_m: float,
    subdivisions: int = 1,
) -> np.ndarray:
    """Every edge of the regular grid over the box, cut in `subdivisions` pieces: (M, 2, 3)."""
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if lo_a.shape != (3,) or hi_a.shape != (3,) or not np.all(lo_a < hi_a):
        raise UIError(f"lattice box: need lo < hi, each (3,), got {lo_a} / {hi_a}")
    if not spacing_m > 0:
        raise UIError(f"lattice spacing_m: must be > 0, got {spacing_m}")
    if subdivisions < 1:
        raise UIError(f"lattice subdivisions: must be >= 1, got {subdivisions}")
    axes = grid_axes(lo_a, hi_a, spacing_m)
    pieces = []
    t = np.linspace(0.0, 1.0, subdivisions + 1)
    for along in range(3):
        others = [k for k in range(3) if k != along]
        a, b = np.meshgrid(axes[others[0]], axes[others[1]], indexing="ij")
        a, b = a.ravel(), b.ravel()
        coords = axes[along]
        # Fine coordinates along the edge direction, shared by every line in that direction.
        fine = (coords[:-1, None] + (coords[1:] - coords[:-1])[:, None] * t[None, :]).ravel()
        fine = fine.reshape(len(coords) - 1, subdivisions + 1)
        start = fine[:, :-1].ravel()
        end = fine[:, 1:].ravel()
        n_lines, n_pieces = a.size, start.size
        seg = np.empty((n_lines, n_pieces, 2, 3))
        seg[..., 0, along] = start[None, :]
        seg[..., 1, along] = end[None, :]
        for k, values in zip(others, (a, b), strict=False):
            seg[..., :, k] = values[:, None, None]
        pieces.append(seg.reshape(-1, 2, 3))
    return np.concatenate(pieces, axis=0)


def gradient_colors(gradient: np.ndarray, cap: float) -> np.ndarray:
    """(M,) local gradients -> (M, 3) uint8: green at <= 1, yellow at sqrt(cap), red at cap.

    A log scale, because gradients of useful maps sit near 1 and the steep ones span
    decades. Non-finite gradients are drawn magenta (the map is broken there).
    """
    g = np.asarray(gradient, dtype=float)
    t = np.clip(np.log(np.maximum(g, 1.0)) / math.log(cap), 0.0, 1.0)
    red = np.clip(2.0 * t, 0.0, 1.0)
    green = np.clip(2.0 * (1.0 - t), 0.0, 1.0)
    rgb = np.stack([red, green, np.zeros_like(t)], axis=-1) * 220.0 + 20.0
    rgb[~np.isfinite(g)] = (255.0, 0.0, 255.0)
    return rgb.astype(np.uint8)


def local_gradient(jacobians: np.ndarray) -> np.ndarray:
    """Spectral norm of each Jacobian: (M, 3, 3) -> (M,)."""
    J = np.asarray(jacobians, dtype=float)
    finite = np.all(np.isfinite(J), axis=(-2, -1))
    out = np.full(J.shape[0], np.inf)
    if np.any(finite):
        out[finite] = np.linalg.norm(J[finite], ord=2, axis=(-2, -1))
    return out


def warped_lattice(
    map_like: MapLike,
    lo: np.ndarray | tuple[float, float, float],
    hi: np.ndarray | tuple[float, float, float],
    spacing_m: float,
    *,
    subdivisions: int = 4,
    gradient_cap: float = 50.0,
) -> Lattice:
    """Image of the box's grid through `map_like` (anything with `position` and `jacobian`)."""
    src = grid_segments(lo, hi, spacing_m, subdivisions)
    flat = src.reshape(-1, 3)
    image = np.asarray(map_like.position(flat), dtype=float)
    if image.shape != flat.shape:
        raise UIError(f"map.position: returned shape {image.shape}, expected {flat.shape}")
    mid = 0.5 * (src[:, 0] + src[:, 1])
    jac = np.asarray(map_like.jacobian(mid), dtype=float)
    if jac.shape != (mid.shape[0], 3, 3):
        raise UIError(f"map.jacobian: returned shape {jac.shape}, expected {(mid.shape[0], 3, 3)}")
    gradient = local_gradient(jac)
    rgb = gradient_colors(gradient, gradient_cap)
    finite = gradient[np.isfinite(gradient)]
    return Lattice(
        segments=image.reshape(src.shape),
        gradient=gradient,
        colors=np.repeat(rgb[:, None, :], 2, axis=1),
        max_gradient=float(finite.max()) if finite.size else math.inf,
    )
