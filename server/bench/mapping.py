"""`replica bench mapping`: every method on the paper's protocols, beside the paper's numbers.

For each protocol (`server.bench.mapping_protocols.PROTOCOLS`) and each method of
`mapping.METHODS`, every environment is fitted with the method's defaults; a `MappingError`
counts as a failed environment (never a crash; any other exception too, listed apart as an
internal error so that bugs stay visible). Per method it reports: success rate (eq.
F_position < 5 mm, failed fits count as failures), error mean / max [mm] (mean and max over the
fitted environments of eq. F_position, the paper's "Positional Error"; `keypoint_error_max_mm` is
the worst single keypoint), RBF iterations, max gradient (median, max over environments), the
gradient ratio to the keypoints' Lipschitz lower bound, min det and the share of environments
that fold (det not of one sign on the grid) or reverse orientation, fit time (median, p95 [ms]),
single-pose evaluation (position + orientation, median [us]) and batch throughput [points/s].
A `speed` section times DIFF maps of exactly 30 (single pose) and 10 (batch) compositions.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from server.bench.report import add_output_arguments, format_table, write_json

SUCCESS_MM = 5.0
_POSE_CALLS = 200
_BATCH_POINTS = 20_000
#: environments per protocol and method whose evaluation speed is timed
_TIMED_ENVS = 10

#: extra rows: the paper's own choices where replica's defaults differ (name -> method, options)
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "diff:no-backtrack": ("diff", {"backtrack": False}),
    "rdiff:no-backtrack": ("rdiff", {"backtrack": False}),
    "rdiff:origin": ("rdiff", {"center": "origin"}),
    "tadiff:paper-twist": ("tadiff", {"twist": "paper"}),
    "tadiff:no-reflections": ("tadiff", {"reflections": False}),
    # the paper's stopping rule: the mean keypoint error below tol_m (replica: every keypoint)
    "diff:stop-mean": ("diff", {"stop_on": "mean"}),
    "rdiff:stop-mean": ("rdiff", {"stop_on": "mean"}),
    "tadiff:stop-mean": ("tadiff", {"stop_on": "mean"}),
    # Gao et al.'s own code (beta 0.9, L-BFGS-B, always 100 steps): its `mean_rule_*` columns
    # read the same fit where the paper stops it (the mean error first below 5 mm)
    "diff:gao": ("diff", {"variant": "gao"}),
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--protocols", default=None, help="comma-separated protocols (default: all)"
    )
    parser.add_argument(
        "--methods", default=None, help="comma-separated methods (default: all of mapping.METHODS)"
    )
    parser.add_argument(
        "--envs", type=int, default=None, help="at most N environments per protocol (evenly spread)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the generated layouts")
    parser.add_argument("--no-speed", action="store_true", help="skip the speed section")
    add_output_arguments(parser)


def _split(value: str | None, known: Sequence[str], what: str) -> list[str]:
    from mapping import MappingError

    if value is None:
        return list(known)
    names = [v.strip() for v in value.split(",") if v.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise MappingError(f"--{what}: unknown {', '.join(unknown)} (known: {', '.join(known)})")
    return names


def _subset(envs: list[Any], n: int | None) -> list[Any]:
    if n is None or n >= len(envs):
        return envs
    if n <= 0:
        return []
    idx = np.unique(np.linspace(0, len(envs) - 1, n).round().astype(int))
    return [envs[i] for i in idx]


def _time_pose(m: Any, p: np.ndarray, q: np.ndarray, calls: int = _POSE_CALLS) -> float:
    m.pose(p, q)
    ts = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        m.pose(p, q)
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6)


def _time_batch(m: Any, lo: np.ndarray, hi: np.ndarray, n: int = _BATCH_POINTS) -> float:
    P = np.random.default_rng(0).uniform(lo, hi, (n, 3))
    m.position(P[:10])
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        m.position(P)
        best = min(best, time.perf_counter() - t0)
    return n / best


def _finite(xs: list[float]) -> list[float]:
    return [x for x in xs if x is not None and math.isfinite(x)]


def _median(xs: list[float]) -> float | None:
    xs = _finite(xs)
    return float(np.median(xs)) if xs else None


def _max(xs: list[float]) -> float | None:
    xs = _finite(xs)
    return float(np.max(xs)) if xs else None


def run_method(name: str, envs: list[Any], *, timing: bool = True) -> dict[str, Any]:
    """Fit every environment with one method (or variant); aggregate the columns."""
    import mapping

    method, options = VARIANTS.get(name, (name, {}))
    rows: list[dict[str, Any]] = []
    failures: list[str] = []
    internal: list[str] = []
    for i_env, env in enumerate(envs):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t0 = time.perf_counter()
                m = mapping.fit(
                    method,
                    env.src,
                    env.dst,
                    src_wxyz=env.src_wxyz,
                    dst_wxyz=env.dst_wxyz,
                    **options,
                )
                fit_s = time.perf_counter() - t0
                q = mapping.quality(m, env.lo, env.hi, spacing=env.spacing_m)
        except mapping.MappingError as exc:
            failures.append(f"{env.name}: {exc}")
            continue
        except Exception as exc:  # a bug in a method must not end the benchmark: count it
            internal.append(f"{env.name}: {type(exc).__name__}: {exc}")
            continue
        r = m.report
        row = {
            "env": env.name,
            "keypoints": len(env.src),
            "error_mm": r.error_mean_m * 1e3,
            "keypoint_error_max_mm": r.error_max_m * 1e3,
            "iterations": r.iterations,
            "max_gradient": q.max_gradient,
            "gradient_ratio": q.gradient_ratio,
            "lipschitz_lower_bound": q.lipschitz_lower_bound,
            "min_det": q.min_det,
            "folds": q.folds,
            "reversing": q.orientation_reversing,
            "fit_ms": fit_s * 1e3,
        }
        if "steps_to_mean_tol" in r.details:
            row |= _mean_rule_columns(m, env)
        if timing and i_env < _TIMED_ENVS:
            p = 0.5 * (np.asarray(env.lo) + np.asarray(env.hi))
            row["eval_us"] = _time_pose(m, p, np.array([1.0, 0.0, 0.0, 0.0]))
            row["batch_points_per_s"] = _time_batch(m, np.asarray(env.lo), np.asarray(env.hi))
        rows.append(row)
    n = len(envs)
    ok = [r for r in rows if r["error_mm"] < SUCCESS_MM]
    col = lambda key, rs=rows: [r[key] for r in rs if key in r]  # noqa: E731
    fit_ms = col("fit_ms")
    return {
        "n_envs": n,
        "n_failed": len(failures) + len(internal),
        "n_internal_errors": len(internal),
        "success_rate": (len(ok) / n) if n else None,
        "error_mean_mm": float(np.mean(col("error_mm"))) if rows else None,
        "error_max_mm": _max(col("error_mm")),
        "keypoint_error_max_mm": _max(col("keypoint_error_max_mm")),
        "iterations_mean": float(np.mean(col("iterations"))) if rows else None,
        "max_gradient_median": _median(col("max_gradient")),
        "max_gradient_max": _max(col("max_gradient")),
        "gradient_ratio_median": _median(col("gradient_ratio")),
        "gradient_ratio_max": _max(col("gradient_ratio")),
        "lipschitz_lower_bound_median": _median(col("lipschitz_lower_bound")),
        "min_det": (min(_finite(col("min_det"))) if _finite(col("min_det")) else None),
        "fold_rate": (sum(bool(r["folds"]) for r in rows) / len(rows)) if rows else None,
        "reversing_rate": (sum(bool(r["reversing"]) for r in rows) / len(rows)) if rows else None,
        "fit_ms_median": _median(fit_ms),
        "fit_ms_p95": float(np.percentile(fit_ms, 95)) if fit_ms else None,
        # Issue 9's fit targets are per keypoint count (<= 10 ms for K <= 8, <= 100 for 50).
        "fit_ms_median_by_k": {
            str(k): _median([r["fit_ms"] for r in rows if r["keypoints"] == k])
            for k in sorted({r["keypoints"] for r in rows})
        },
        "fit_ms_median_k_le_8": _median([r["fit_ms"] for r in rows if r["keypoints"] <= 8]),
        "eval_us_median": _median(col("eval_us")),
        "batch_points_per_s": _median(col("batch_points_per_s")),
        **_mean_rule_summary(rows),
        "failures": failures[:5],
        "internal_errors": internal[:5],
        "per_env": rows,
    }


def _mean_rule_columns(m: Any, env: Any) -> dict[str, Any]:
    """A fixed-step fit read where the paper's rule stops it: the first step whose mean error
    is below 5 mm (else the last), its error and the max gradient of the map up to there."""
    import mapping
    from mapping.steps import StepMap, Steps

    hist = m.report.details["error_history_m"]
    s = m.report.details["steps_to_mean_tol"]
    reached = s is not None
    s = len(hist) - 1 if s is None else s
    st = m.steps
    head = Steps(
        st.kind[:s], st.centre[:s], st.rho[:s], st.vec[:s], st.origin[:s],
        st.o_centre[: s + 1], st.o_rho[: s + 1], st.o_rotvec[: s + 1],
    )  # fmt: skip
    cut = StepMap(method=m.method, src=m.src, dst=m.dst, report=m.report, steps=head)
    q = mapping.quality(cut, env.lo, env.hi, spacing=env.spacing_m)
    return {
        "mean_rule_reached": reached,
        "mean_rule_steps": s,
        "mean_rule_error_mm": hist[s] * 1e3,
        "mean_rule_max_gradient": q.max_gradient,
    }


def _mean_rule_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    rs = [r for r in rows if "mean_rule_steps" in r]
    if not rs:
        return {}
    return {
        "mean_rule_success_rate": sum(bool(r["mean_rule_reached"]) for r in rs) / len(rs),
        "mean_rule_steps_mean": float(np.mean([r["mean_rule_steps"] for r in rs])),
        "mean_rule_error_mean_mm": float(np.mean([r["mean_rule_error_mm"] for r in rs])),
        "mean_rule_error_max_mm": _max([r["mean_rule_error_mm"] for r in rs]),
        "mean_rule_max_gradient_median": _median([r["mean_rule_max_gradient"] for r in rs]),
    }


def gao_speed(n_envs: int = 20, n_scipy: int = 3) -> dict[str, Any]:
    """Fit time of `variant="gao"` at K = 4 and 100 steps (sim2's layouts, no orientations)
    beside the same loop through scipy `minimize` as their code calls it, in the same run."""
    import mapping
    from mapping import gao
    from server.bench.mapping_protocols import PROTOCOLS

    envs = PROTOCOLS["sim2"].make(0)[:n_envs]
    mapping.fit("diff", envs[0].src, envs[0].dst, variant="gao")  # compiled, loaded
    fast, steps, scipy_ms = [], [], []
    for env in envs:
        t0 = time.perf_counter()
        m = mapping.fit("diff", env.src, env.dst, variant="gao", max_iterations=100)
        fast.append((time.perf_counter() - t0) * 1e3)
        steps.append(m.report.iterations)
    for env in envs[:n_scipy]:
        t0 = time.perf_counter()
        gao.positions_numpy(env.src, env.dst, 100, 0.6, gao.GAO_BETA)
        scipy_ms.append((time.perf_counter() - t0) * 1e3)
    return {
        "envs": len(envs),
        "steps_mean": float(np.mean(steps)),
        "fit_ms_median": _median(fast),
        "fit_ms_p95": float(np.percentile(fast, 95)),
        "their_loop_through_scipy_ms_median": _median(scipy_ms),
        "their_loop_envs": len(scipy_ms),
    }


def _gao_speed_rows(g: dict[str, Any]) -> list[list[Any]]:
    scipy_ms = g["their_loop_through_scipy_ms_median"]
    return [
        ["diff variant=gao", g["envs"], g["steps_mean"], g["fit_ms_median"], g["fit_ms_p95"]],
        ["their loop via scipy", g["their_loop_envs"], None, scipy_ms, None],
    ]


def speed_section() -> dict[str, Any]:
    """DIFF maps of exactly 30 and 10 compositions (with orientations) timed for the targets."""
    import mapping

    rng = np.random.default_rng(12345)
    src = rng.uniform(0.1, 0.6, (8, 3))
    dst = rng.uniform(0.1, 0.6, (8, 3))
    sq = rng.normal(size=(8, 4))
    dq = rng.normal(size=(8, 4))
    out: dict[str, Any] = {}
    for n_steps, key in ((30, "pose30"), (10, "batch10")):
        m = mapping.fit(
            "diff",
            src,
            dst,
            src_wxyz=sq,
            dst_wxyz=dq,
            tol_m=1e-9,
            tol_rad=1e-9,
            max_iterations=n_steps,
        )
        p = np.array([0.35, 0.35, 0.35])
        q = np.array([1.0, 0.0, 0.0, 0.0])
        out[key] = {
            "compositions": m.report.iterations,
            "orientation_compositions": m.report.orientation_iterations,
            "eval_us_median": _time_pose(m, p, q, calls=2000),
            "batch_points_per_s": _time_batch(m, np.full(3, 0.1), np.full(3, 0.6), n=200_000),
        }
    out["gao_fit"] = gao_speed()
    return out


_HEADERS = [
    "method",
    "ok%",
    "err mm",
    "err max",
    "iters",
    "grad med",
    "grad max",
    "ratio",
    "min det",
    "fold%",
    "rev%",
    "fit ms",
    "p95",
    "eval us",
    "batch pt/s",
    "failed",
]


def _pct(x: float | None) -> float | None:
    return None if x is None else 100.0 * x


def _table(name: str, desc: str, res: dict[str, Any], paper: dict[str, dict[str, float]]) -> str:
    rows = []
    for method, r in res.items():
        rows.append(
            [
                method,
                _pct(r["success_rate"]),
                r["error_mean_mm"],
                r["error_max_mm"],
                r["iterations_mean"],
                r["max_gradient_median"],
                r["max_gradient_max"],
                r["gradient_ratio_median"],
                r["min_det"],
                _pct(r["fold_rate"]),
                _pct(r["reversing_rate"]),
                r["fit_ms_median"],
                r["fit_ms_p95"],
                r["eval_us_median"],
                r["batch_points_per_s"],
                r["n_failed"],
            ]
        )
    text = format_table(_HEADERS, rows, title=f"== {name}: {desc} ==")
    if paper:
        prow = []
        for metric, by_method in paper.items():
            for method, value in by_method.items():
                ours = res.get(method, {}).get(metric)
                if metric == "success_rate":
                    value, ours = _pct(value), _pct(ours)
                prow.append([metric, method, value, ours])
        text += "\n" + format_table(
            ["metric", "method", "paper", "replica"], prow, title="   beside the paper"
        )
    return text


def run(args: argparse.Namespace) -> int:
    import mapping
    from server.bench.mapping_protocols import PROTOCOLS

    protocols = _split(args.protocols, list(PROTOCOLS), "protocols")
    methods = _split(args.methods, [*mapping.METHODS, *VARIANTS], "methods")
    warm = mapping.warmup()
    results: dict[str, Any] = {"protocols": {}, "paper": {}, "descriptions": {}}
    for name in protocols:
        proto = PROTOCOLS[name]
        envs = _subset(list(proto.make(args.seed)), args.envs)
        res = {}
        for method in methods:
            res[method] = run_method(method, envs)
        results["protocols"][name] = res
        results["paper"][name] = proto.paper
        results["descriptions"][name] = proto.description
        print(_table(name, proto.description, res, proto.paper), flush=True)
        print()
    if not args.no_speed:
        sp = speed_section()
        results["speed"] = sp
        print(
            format_table(
                ["map", "compositions", "pose us (median)", "batch points/s"],
                [
                    [k, v["compositions"], v["eval_us_median"], v["batch_points_per_s"]]
                    for k, v in sp.items()
                    if k != "gao_fit"
                ],
                title="== speed: DIFF maps with orientation ==",
            )
        )
        g = sp["gao_fit"]
        print(
            format_table(
                ["fit", "envs", "steps", "ms (median)", "p95"],
                _gao_speed_rows(g),
                title="== speed: DIFF as Gao et al.'s code, K = 4, 100 steps (sim2 layouts) ==",
            )
        )
    results["settings"] = {
        "seed": args.seed,
        "envs": args.envs,
        "methods": methods,
        "success_mm": SUCCESS_MM,
        "kernel_warmup_s": warm,
    }
    write_json(args.json, "mapping", results)
    return 0
