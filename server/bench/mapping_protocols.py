"""The paper's protocols for `replica bench mapping`, as seeded environment generators.

Each protocol is a `Protocol(name, make(seed) -> list[Environment], paper, description)`; the
registry `PROTOCOLS` also picks up `server.bench.mapping_protocols_k.PROTOCOLS` (many-keypoint
protocols of the certified method) when that module exists.

- `sim1` (Simulation 1): 4 target objects, each surrounded by sub-keypoints 0.05 m away along
  x, y and z: a 3 x 3 x 3 lattice of 27 points per target (the target at its centre), 108
  keypoints in all. The paper does not give the layouts; here the primary targets are 4 points
  uniform in [0.1, 0.6]^3 (at least 0.15 m apart) and each of the 3 follower environments
  ("planes") is the same layout turned about its centroid by 30, 60 and 90 degrees about a
  tilted axis, each target then moved 3 cm and spun up to 15 degrees about itself, its
  lattice carried along rigidly (so no affine map fits it).
  Gradient grid: the source keypoints' bounding box padded by 0.05 m.
- `sim2` (Simulation 2): 100 environments, K = 4; the goal keypoints are uniform in
  [0.1, 0.6]^3 as in the paper, and so are the primary keypoints (independently: the paper
  does not state them; about half such layouts are mirror images of each other). Gradient
  grid [0.1, 0.6]^3 at 0.02 m.
- `exp1` / `exp1_reverse` (Experiment 1, Table II): `exp1` maps the left arm's targets to the
  right arm's (the text makes the left arm primary); `exp1_reverse` maps right to left, which
  reproduces the paper's Table III better (see mapping/README.md).
- `exp2` / `exp2_reverse` (Experiment 2, Table II's AprilTag detections): left to right and
  right to left; the paper gives no numbers for it.
For the experiments the gradient grid is the source keypoints' bounding box padded by 0.05 m.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from typing import Any

import numpy as np

SPACING_M = 0.02
PAD_M = 0.05


@dataclasses.dataclass(frozen=True)
class Environment:
    """One environment: keypoints (K, 3) [m], optional orientations, the gradient grid box."""

    name: str
    src: np.ndarray
    dst: np.ndarray
    lo: tuple[float, float, float] = (0.1, 0.1, 0.1)
    hi: tuple[float, float, float] = (0.6, 0.6, 0.6)
    spacing_m: float = SPACING_M
    src_wxyz: np.ndarray | None = None
    dst_wxyz: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Protocol:
    name: str
    make: Callable[[int], list[Any]]
    description: str
    #: the paper's published numbers: metric -> method -> value
    paper: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)


# Table II of the paper [m]
EXP1_RIGHT = np.array(
    [[0.50, 0.20, 1.20], [0.70, 0.20, 1.20], [0.70, 0.40, 1.20], [0.50, 0.40, 1.20]]
)
EXP1_LEFT = np.array(
    [[0.79, 0.48, 1.02], [0.55, 0.16, 1.22], [0.45, 0.41, 1.26], [0.68, 0.24, 1.02]]
)
EXP2_RIGHT = np.array(
    [[0.492, 0.502, 0.898], [0.488, 0.163, 0.919], [0.721, 0.164, 0.927], [0.756, 0.506, 0.905]]
)
EXP2_LEFT = np.array(
    [[0.746, 0.344, 1.061], [0.482, 0.334, 0.912], [0.849, 0.146, 0.961], [0.564, 0.059, 0.896]]
)


def _padded_box(src: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    lo = tuple(float(x) for x in src.min(axis=0) - PAD_M)
    hi = tuple(float(x) for x in src.max(axis=0) + PAD_M)
    return lo, hi


def _env(name: str, src: np.ndarray, dst: np.ndarray) -> Environment:
    lo, hi = _padded_box(src)
    return Environment(name, src, dst, lo, hi)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def _separated(rng: np.random.Generator, k: int, min_sep: float) -> np.ndarray:
    pts: list[np.ndarray] = []
    while len(pts) < k:
        p = rng.uniform(0.1, 0.6, 3)
        if all(np.linalg.norm(p - q) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def sim1(seed: int = 0) -> list[Environment]:
    rng = np.random.default_rng(seed)
    targets = _separated(rng, 4, 0.15)
    offsets = (
        np.array(
            [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=float
        )
        * 0.05
    )
    src = (targets[:, None, :] + offsets[None]).reshape(-1, 3)
    centre = targets.mean(axis=0)
    axis = np.array([0.3, -0.2, 1.0])
    envs = []
    for i, deg in enumerate((30.0, 60.0, 90.0)):
        R = _rotation(axis, math.radians(deg))
        parts = []
        for t in targets:
            # each target: carried by the turned layout, moved 3 cm, spun up to 15 degrees
            move = rng.normal(size=3)
            move *= 0.03 / np.linalg.norm(move)
            spin = _rotation(rng.normal(size=3), math.radians(rng.uniform(-15.0, 15.0)))
            t_new = (t - centre) @ R.T + centre + move
            parts.append(t_new + offsets @ (R @ spin).T)
        envs.append(_env(f"plane{i + 1}-{int(deg)}deg", src, np.concatenate(parts)))
    return envs


def sim2(seed: int = 0, n: int = 100) -> list[Environment]:
    rng = np.random.default_rng(seed)
    envs = []
    for i in range(n):
        src = rng.uniform(0.1, 0.6, (4, 3))
        dst = rng.uniform(0.1, 0.6, (4, 3))
        envs.append(Environment(f"env{i:03d}", src, dst))
    return envs


def exp1(seed: int = 0) -> list[Environment]:
    return [_env("left-to-right", EXP1_LEFT, EXP1_RIGHT)]


def exp1_reverse(seed: int = 0) -> list[Environment]:
    return [_env("right-to-left", EXP1_RIGHT, EXP1_LEFT)]


def exp2(seed: int = 0) -> list[Environment]:
    return [_env("left-to-right", EXP2_LEFT, EXP2_RIGHT)]


def exp2_reverse(seed: int = 0) -> list[Environment]:
    return [_env("right-to-left", EXP2_RIGHT, EXP2_LEFT)]


_SIM2_PAPER = {
    "error_max_mm": {"diff": 145.0, "rdiff": 211.0, "tadiff": 4.73},
    "success_rate": {"diff": 0.90, "rdiff": 0.87, "tadiff": 1.00},
    "iterations_mean": {"diff": 39.0, "rdiff": 29.0, "tadiff": 10.0},
    # Gao et al.'s code read where the paper stops it (server.bench.mapping, `mean_rule_*`)
    "mean_rule_error_max_mm": {"diff:gao": 145.0},
    "mean_rule_success_rate": {"diff:gao": 0.90},
    "mean_rule_steps_mean": {"diff:gao": 39.0},
}
_EXP1_PAPER = {
    "error_mean_mm": {"diff": 3.26, "rdiff": 3.36, "tadiff": 2.94},
    "max_gradient_median": {"diff": 44.13, "rdiff": 5.41, "tadiff": 5.39},
    "iterations_mean": {"diff": 88.0, "rdiff": 28.0, "tadiff": 4.0},
    "mean_rule_error_mean_mm": {"diff:gao": 3.26},
    "mean_rule_max_gradient_median": {"diff:gao": 44.13},
    "mean_rule_steps_mean": {"diff:gao": 88.0},
}
_SIM1_PAPER = {  # "Plane 3"
    "error_mean_mm": {"diff": 18.65, "rdiff": 5.58},
    "mean_rule_error_mean_mm": {"diff:gao": 18.65},
}

PROTOCOLS: dict[str, Protocol] = {
    "sim1": Protocol(
        "sim1", sim1, "Simulation 1: 4 targets x 27 sub-keypoints, 3 turned layouts", _SIM1_PAPER
    ),
    "sim2": Protocol(
        "sim2", sim2, "Simulation 2: 100 random K=4 layouts in [0.1, 0.6]^3", _SIM2_PAPER
    ),
    "exp1": Protocol(
        "exp1", exp1, "Experiment 1, left arm -> right arm (the text's direction)", _EXP1_PAPER
    ),
    "exp1_reverse": Protocol(
        "exp1_reverse", exp1_reverse, "Experiment 1, right arm -> left arm", _EXP1_PAPER
    ),
    "exp2": Protocol("exp2", exp2, "Experiment 2 (AprilTag positions), left -> right"),
    "exp2_reverse": Protocol(
        "exp2_reverse", exp2_reverse, "Experiment 2 (AprilTag positions), right -> left"
    ),
}


def _load_extra() -> None:
    try:
        mod = importlib.import_module("server.bench.mapping_protocols_k")
    except ModuleNotFoundError as exc:
        if exc.name != "server.bench.mapping_protocols_k":
            raise
        return
    for name, item in getattr(mod, "PROTOCOLS", {}).items():
        if name in PROTOCOLS:
            continue
        if isinstance(item, Protocol):
            PROTOCOLS[name] = item
        else:
            doc = (getattr(item, "__doc__", None) or name).strip().splitlines()[0]
            PROTOCOLS[name] = Protocol(
                name, item, doc, dict(getattr(mod, "PAPER", {}).get(name, {}))
            )


_load_extra()
