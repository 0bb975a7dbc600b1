"""Fuse a keypoint's observations across frames, tags and cameras, rejecting outliers.

A tag's pose from one view is precise across the line of sight (~distance * corner error /
focal length) but poor along it (~distance * corner error / tag side in pixels, about
f / side times worse). Each observation therefore carries an anisotropic information matrix;
the fused position is the information-weighted mean, so a second camera from another
direction removes most of the depth error (triangulation in effect).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Corner noise floor used in the weights [px]: rendered and real corners are never exact.
MIN_CORNER_SIGMA_PX = 0.15


@dataclass(frozen=True)
class Observation:
    """One view of a keypoint: position (3,) [m] and ray (3,) unit vector from the camera,
    both in the workspace frame; sigma_across_m / sigma_along_m: predicted standard
    deviations across and along the ray [m]."""

    position: np.ndarray
    ray: np.ndarray
    sigma_across_m: float
    sigma_along_m: float

    @property
    def information(self) -> np.ndarray:
        """(3, 3) inverse covariance [1/m^2]."""
        uu = np.outer(self.ray, self.ray)
        return (np.eye(3) - uu) / self.sigma_across_m**2 + uu / self.sigma_along_m**2


def observation(
    position: np.ndarray,
    camera_position: np.ndarray,
    focal_px: float,
    side_px: float,
    corner_sigma_px: float,
    offset_m: float = 0.0,
) -> Observation:
    """Observation with the error model above; offset_m is the tag-to-keypoint distance,
    whose direction is as uncertain as the tag's orientation (~corner error / side)."""
    ray = np.asarray(position, float) - np.asarray(camera_position, float)
    dist = float(np.linalg.norm(ray))
    ray = ray / max(dist, 1e-12)
    sig = max(float(corner_sigma_px), MIN_CORNER_SIGMA_PX)
    side = max(float(side_px), 1.0)
    tilt = offset_m * sig / side
    across = float(np.hypot(dist * sig / focal_px, tilt))
    along = float(np.hypot(dist * 0.7 * sig / side, tilt))
    return Observation(np.asarray(position, float), ray, across, max(along, across))


@dataclass(frozen=True)
class Fused:
    """Robust fusion of N observations.

    position: (3,) [m]; inliers: (N,) bool; spread_m: largest distance of an inlier to
    `position` [m]; sigma_m: predicted standard deviation of `position` (root of the largest
    eigenvalue of the fused covariance) [m].
    """

    position: np.ndarray
    inliers: np.ndarray
    spread_m: float
    sigma_m: float


def _weighted(obs: list[Observation], mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    info = np.zeros((3, 3))
    rhs = np.zeros(3)
    for o, keep in zip(obs, mask, strict=True):
        if keep:
            L = o.information
            info += L
            rhs += L @ o.position
    return np.linalg.solve(info, rhs), info


def fuse_observations(
    observations: list[Observation], *, floor_m: float = 0.005, max_sigmas: float = 4.0
) -> Fused:
    """Information-weighted mean with iterative rejection.

    The worst observation is dropped while its Mahalanobis distance to the current estimate
    exceeds `max_sigmas` AND it lies farther than `floor_m` from it (the floor keeps an
    optimistic error model from rejecting honest data), as long as more than two remain.
    Two observations that disagree cannot say which is wrong: both are kept.
    """
    obs = list(observations)
    if not obs:
        raise ValueError("observations: need at least one")
    mask = np.ones(len(obs), dtype=bool)
    # Start from the coordinate-wise median: a gross outlier cannot drag it.
    P = np.array([o.position for o in obs])
    if len(obs) >= 3:
        median = np.median(P, axis=0)
        far = np.linalg.norm(P - median, axis=1) > max(
            10 * floor_m, 5 * float(np.median(np.linalg.norm(P - median, axis=1)))
        )
        if (~far).sum() >= 2:
            mask &= ~far
    while True:
        position, info = _weighted(obs, mask)
        if mask.sum() <= 2:
            break
        worst, worst_m = -1, 0.0
        for i, o in enumerate(obs):
            if not mask[i]:
                continue
            r = o.position - position
            m = float(np.sqrt(r @ o.information @ r))
            if m > worst_m and np.linalg.norm(r) > floor_m:
                worst, worst_m = i, m
        if worst < 0 or worst_m <= max_sigmas:
            break
        mask[worst] = False
    spread = float(np.linalg.norm(P[mask] - position, axis=1).max())
    sigma = float(np.sqrt(np.linalg.eigvalsh(np.linalg.inv(info)).max()))
    return Fused(position, mask, spread, sigma)
