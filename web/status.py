"""Text of the status panel, the control banner and the fit report (Markdown)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from web.control import ControlState
from web.widgets import label_of


def field_of(obj: Any, name: str, default: Any = None) -> Any:
    """A field of a report / quality given as an object or as a JSON mapping."""
    if obj is None:
        return default
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _mm(value_m: Any) -> str:
    try:
        v = float(value_m)
    except (TypeError, ValueError):
        return "–"
    return f"{v * 1e3:.1f} mm" if math.isfinite(v) else "–"


def _num(value: Any, fmt: str = ".3g") -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "–"
    return format(v, fmt) if math.isfinite(v) else str(v)


def loop_state(snapshot: Any) -> str:
    """One word for the loop: E-STOP, FAULT, ENGAGED or disengaged."""
    if snapshot.estop:
        return "E-STOP"
    if snapshot.fault:
        return "FAULT"
    return "ENGAGED" if snapshot.engaged else "disengaged"


def status_markdown(snapshot: Any) -> str:
    """Loop rate, tick p99, deadline misses, watchdog / fault, limiter and tracking error."""
    fault = snapshot.fault or "none"
    head = [
        f"**State:** {loop_state(snapshot)}",
        f"**Loop rate:** {_num(snapshot.rate_hz, '.1f')} Hz · "
        f"**tick p99:** {_num(getattr(snapshot, 'tick_p99_ms', math.nan), '.2f')} ms",
        f"**Deadline misses:** {snapshot.deadline_misses}",
        f"**Watchdog / fault:** {fault}",
    ]
    lines = [
        "  \n".join(head),
        "",
        "| arm | tracking error | speed | limiter |",
        "| --- | --- | --- | --- |",
    ]
    for name, robot in snapshot.robots.items():
        limited = "**LIMITING**" if getattr(robot, "limited", False) else "off"
        if getattr(robot, "fault", None):
            limited += f" · fault: {robot.fault}"
        speed = _num(getattr(robot, "speed_mps", math.nan), ".3f")
        error = _mm(getattr(robot, "tracking_error_m", None))
        lines.append(f"| {name} | {error} | {speed} m/s | {limited} |")
    return "\n".join(lines)


def control_markdown(state: ControlState, client_id: int) -> str:
    """Tell the tab whether it commands or watches."""
    if state.holds(client_id):
        return "**You hold control.** Other tabs watch."
    if state.owner is None:
        return "**Watching.** Nobody holds control: press *Take control* to drive."
    return f"**Watching.** Tab {state.owner} holds control; *Take control* to drive."


def report_markdown(active: Any) -> str:
    """Fit report of a follower's active map: keypoint error, max gradient, min det,
    iterations, fit time (fields missing from the report show as –)."""
    if active is None:
        return "_No map: pick a method to fit one._"
    report, quality = active.report, active.quality
    lines = [f"**Method:** {label_of(active.method)}"]
    if active.map_id is not None:
        lines[0] += f" · map {active.map_id}"
    if report is not None:
        lines.append(
            f"**Keypoint error:** mean {_mm(field_of(report, 'error_mean_m', None))}, "
            f"max {_mm(field_of(report, 'error_max_m', None))}"
        )
        converged = field_of(report, "converged", None)
        tail = "" if converged is None else (" (converged)" if converged else " (NOT converged)")
        lines.append(
            f"**Iterations:** {field_of(report, 'iterations', '–')}{tail} · "
            f"**fit time:** {_num(field_of(report, 'fit_s', None), '.3f')} s"
        )
    if quality is not None:
        folds = field_of(quality, "folds", None)
        fold_text = " · **FOLDS**" if folds else ""
        lines.append(
            f"**Max gradient:** {_num(field_of(quality, 'max_gradient', None))} · "
            f"**min det:** {_num(field_of(quality, 'min_det', None))}{fold_text}"
        )
    return "  \n".join(lines)
