"""`replica bench capture`: AprilTag detection + pose time per frame, and keypoint accuracy.

Frames are rendered offscreen from the twin (tags on every face of every target block, see
`sim.capture.twin`): detection + pose time per frame at 640x480 and 1280x960 (rendering not
included), and the captured keypoints against the true block centres over random block
layouts (all scene cameras fused per workspace).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json

RESOLUTIONS = ((640, 480), (1280, 960))
# Where random blocks go, in each workspace frame [m] (reachable, on or above the table).
LAYOUT_LO = np.array([0.40, 0.05, 0.92])
LAYOUT_HI = np.array([0.85, 0.55, 1.26])
MIN_SEPARATION_M = 0.12


def configure(parser: argparse.ArgumentParser) -> None:
    add_output_arguments(parser)
    parser.add_argument("--layouts", type=int, default=20, help="random block layouts (20)")
    parser.add_argument("--seed", type=int, default=0, help="layout random seed (0)")
    parser.add_argument(
        "--repeats", type=int, default=5, help="timed detections per rendered frame (5)"
    )
    parser.add_argument(
        "--error-resolutions",
        default="1280x960,640x480",
        help="resolutions of the accuracy runs (1280x960,640x480); the "
        "first gives error_mm_median / error_mm_max",
    )
    parser.add_argument(
        "--cell", type=Path, default=None, metavar="FILE", help="cell file (default: the paper's)"
    )


def _resolutions(text: str) -> list[tuple[int, int]]:
    from server.errors import SettingsError

    out = []
    for part in text.split(","):
        try:
            w, h = (int(v) for v in part.lower().split("x"))
        except ValueError:
            raise SettingsError(f"--error-resolutions: {part!r} is not WIDTHxHEIGHT") from None
        if not (16 <= w <= 4096 and 16 <= h <= 4096):
            raise SettingsError(f"--error-resolutions: {part!r} out of 16..4096")
        out.append((w, h))
    return out


def random_layout(rng: np.random.Generator, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Keypoints at least MIN_SEPARATION_M apart inside the layout box."""
    for _ in range(1000):
        pts = rng.uniform(LAYOUT_LO, LAYOUT_HI, size=(len(names), 3))
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        if d[np.triu_indices(len(names), 1)].min() >= MIN_SEPARATION_M:
            return {n: p for n, p in zip(names, pts, strict=True)}
    raise RuntimeError("could not place the blocks apart")


def _twin(cell: Any) -> tuple[Any, Any, Any]:
    import mujoco

    from sim import build_model, build_spec
    from sim.capture import add_tags

    spec = build_spec(cell)
    tags = add_tags(spec, cell)
    model = build_model(cell, spec)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    return tags, model, data


def _errors(cell: Any, tags: Any, model: Any, data: Any, w: int, h: int) -> tuple[list[float], int]:
    from sim.capture import CaptureError, Frame, TwinRenderer, capture_keypoints, twin_camera

    cams = [model.camera(i).name for i in range(model.ncam)]
    with TwinRenderer(model, w, h) as r:
        images = {c: r.render(data, c) for c in cams}
    errors, missing = [], 0
    for arm in cell.arms:
        frames = [
            Frame(img, twin_camera(model, data, c, w, h, arm.T_world_workspace))
            for c, img in images.items()
        ]
        try:
            res = capture_keypoints(frames, tags.tag_maps[arm.name])
        except CaptureError:
            missing += len(arm.keypoints)
            continue
        missing += len(res.missing)
        errors.extend(
            1000.0 * float(np.linalg.norm(p - arm.keypoints[k])) for k, p in res.keypoints.items()
        )
    return errors, missing


def _frame_times(repeats: int, cell: Any) -> dict[str, dict[str, float]]:
    from sim.capture import TwinRenderer, detect_tags, estimate_tag_pose, twin_camera

    tags, model, data = _twin(cell)
    size = next(iter(tags.tag_maps.values())).tag_size_m
    cams = [model.camera(i).name for i in range(model.ncam)]
    out = {}
    for w, h in RESOLUTIONS:
        with TwinRenderer(model, w, h) as r:
            frames = [(r.render(data, c), twin_camera(model, data, c, w, h)) for c in cams]
        times, counts = [], []
        for img, cam in frames:
            for _ in range(repeats):
                t0 = time.perf_counter()
                dets = detect_tags(img)
                for d in dets:
                    estimate_tag_pose(d, cam, size)
                times.append(1000.0 * (time.perf_counter() - t0))
            counts.append(len(dets))
        out[f"{w}x{h}"] = {
            "median_ms": float(np.median(times)),
            "p95_ms": float(np.percentile(times, 95)),
            "tags_per_frame": float(np.mean(counts)),
        }
    return out


def run(args: argparse.Namespace) -> int:
    import ctypes.util
    import os

    # MuJoCo reads MUJOCO_GL when it is imported: before anything imports sim.
    os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "osmesa")
    from dataclasses import replace

    from server.errors import SettingsError
    from sim.cell_file import load_cell

    if not 1 <= args.layouts <= 1000:
        raise SettingsError("--layouts: must be in 1..1000")
    if not 1 <= args.repeats <= 100:
        raise SettingsError("--repeats: must be in 1..100")
    resolutions = _resolutions(args.error_resolutions)

    t_start = time.perf_counter()
    base = load_cell(args.cell)
    frame = _frame_times(args.repeats, base)
    rng = np.random.default_rng(args.seed)
    per_res: dict[str, dict[str, Any]] = {
        f"{w}x{h}": {"errors": [], "missing": 0} for w, h in resolutions
    }
    for _ in range(args.layouts):
        # The cell's arms where they stand, each with a random layout of its blocks.
        arms = tuple(
            replace(a, keypoints=random_layout(rng, tuple(a.keypoints))) for a in base.arms
        )
        cell = replace(base, arms=arms)
        tags, model, data = _twin(cell)
        for w, h in resolutions:
            errs, missing = _errors(cell, tags, model, data, w, h)
            per_res[f"{w}x{h}"]["errors"].extend(errs)
            per_res[f"{w}x{h}"]["missing"] += missing

    accuracy = {}
    for key, d in per_res.items():
        e = np.array(d["errors"]) if d["errors"] else np.array([np.nan])
        accuracy[key] = {
            "error_mm_median": float(np.median(e)),
            "error_mm_p95": float(np.percentile(e, 95)),
            "error_mm_max": float(np.max(e)),
            "captured": len(d["errors"]),
            "missing": int(d["missing"]),
        }
    first = accuracy[f"{resolutions[0][0]}x{resolutions[0][1]}"]
    results = {
        "error_mm_median": first["error_mm_median"],
        "error_mm_max": first["error_mm_max"],
        "frame_ms": {k: v["median_ms"] for k, v in frame.items()},
        "frame": frame,
        "accuracy": accuracy,
        "layouts": args.layouts,
        "seed": args.seed,
        "targets": {"error_mm_median_max": 5.0},
        "wall_s": time.perf_counter() - t_start,
    }
    rows = [
        [
            k,
            frame[k]["median_ms"] if k in frame else None,
            frame[k]["p95_ms"] if k in frame else None,
            frame[k]["tags_per_frame"] if k in frame else None,
            accuracy[k]["error_mm_median"] if k in accuracy else None,
            accuracy[k]["error_mm_p95"] if k in accuracy else None,
            accuracy[k]["error_mm_max"] if k in accuracy else None,
            accuracy[k]["missing"] if k in accuracy else None,
        ]
        for k in dict.fromkeys([*frame, *accuracy])
    ]
    print(
        format_table(
            [
                "resolution",
                "frame ms",
                "p95 ms",
                "tags/frame",
                "err mm med",
                "err mm p95",
                "err mm max",
                "missing",
            ],
            rows,
            title=f"AprilTag capture: {args.layouts} random layouts x 2 workspaces x 4 blocks "
            "(all scene cameras fused); target median <= 5 mm at 1280x960",
        )
    )
    write_json(args.json, "capture", results)
    return 0
