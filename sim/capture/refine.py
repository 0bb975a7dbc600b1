"""Sub-pixel tag corners from straight-edge fits.

cv2.aruco's corners are biased ~0.5 px inward (NONE, CONTOUR) or scattered ~0.7 px RMS
(SUBPIX) on small tags, and its AprilTag refinement is 100x slower and drops small tags.
Fitting a line to each edge of the black square (gradient centroids along its normal, as the
AprilTag library does) gives ~0.15 px at ~0.1 ms per tag, which is what a few-millimetre
pose needs.
"""

from __future__ import annotations

import numpy as np

# Largest corner move accepted from the refinement [px]; larger means it locked onto
# something else (a neighbouring edge, clutter) and the raw corner is kept.
_MAX_SHIFT_PX = 2.0


def _fit_line(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted total least squares: (point on line (2,), unit direction (2,))."""
    w = weights / weights.sum()
    centre = (points * w[:, None]).sum(0)
    X = (points - centre) * np.sqrt(w)[:, None]
    _, _, vt = np.linalg.svd(X, full_matrices=False)
    return centre, vt[0]


def _intersect(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> np.ndarray:
    A = np.column_stack([d1, -d2])
    t = np.linalg.solve(A, p2 - p1)
    return p1 + t[0] * d1


def refine_corners(gray: np.ndarray, corners_px: np.ndarray) -> np.ndarray:
    """(4, 2) corners of a dark square on a light margin -> refined (4, 2) [px].

    gray: (H, W) uint8. Pixel centres are at integer coordinates (OpenCV camera model).
    Returns the input unchanged when an edge cannot be measured.
    """
    import cv2

    c = np.asarray(corners_px, dtype=float).reshape(4, 2)
    centre = c.mean(0)
    side = float(np.linalg.norm(c - np.roll(c, -1, 0), axis=1).min())
    # Search within half a tag cell of the edge: the black border is one cell wide.
    reach = float(np.clip(0.5 * side / 8.0, 1.0, 4.0))
    offsets = np.arange(-reach, reach + 1e-9, 0.25)
    n_samples = int(np.clip(side / 2.0, 6, 60))
    # Sample from a float crop around the tag only (converting the whole frame per tag
    # would cost more than the detection).
    pad = int(np.ceil(reach + _MAX_SHIFT_PX + 2))
    x0 = max(int(np.floor(c[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(c[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(c[:, 0].max())) + pad + 1, gray.shape[1])
    y1 = min(int(np.ceil(c[:, 1].max())) + pad + 1, gray.shape[0])
    roi = gray[y0:y1, x0:x1].astype(np.float32)
    origin = np.array([x0, y0], dtype=float)
    ts = np.linspace(0.12, 0.88, n_samples)
    a = c
    b = np.roll(c, -1, axis=0)
    d = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-9)
    normal = np.column_stack([d[:, 1], -d[:, 0]])
    outward = np.sign(np.sum(normal * (a - centre), axis=1, keepdims=True))
    normal = normal * np.where(outward == 0, 1.0, outward)
    # (4 edges, samples, 2) points on the edges, then (4, samples, offsets, 2) profiles:
    # one remap call for the whole tag.
    base = a[:, None, :] + ts[None, :, None] * (b - a)[:, None, :]
    pts = base[:, :, None, :] + offsets[None, None, :, None] * normal[:, None, None, :]
    flat = (pts - origin).reshape(-1, len(offsets), 2).astype(np.float32)
    prof = (
        cv2.remap(
            roi, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        .astype(float)
        .reshape(4, n_samples, len(offsets))
    )
    grad = np.clip(np.diff(prof, axis=2), 0.0, None)
    mid = 0.5 * (offsets[1:] + offsets[:-1])
    strength = grad.sum(axis=2)
    lines = []
    for i in range(4):
        ok = strength[i] > 1e-6
        if ok.sum() < 3:
            return c
        shift = (grad[i, ok] * mid).sum(axis=1) / strength[i, ok]
        lines.append(_fit_line(base[i, ok] + shift[:, None] * normal[i], strength[i, ok]))
    refined = np.array([_intersect(*lines[(i - 1) % 4], *lines[i]) for i in range(4)])
    if not np.all(np.isfinite(refined)) or np.abs(refined - c).max() > _MAX_SHIFT_PX:
        return c
    return refined
