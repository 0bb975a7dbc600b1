"""Start the operator UI: adapt the server's services to the ports `web` defines.

The UI acts through the same service objects as the REST routes (`TeleopService` for the
target, clutch, e-stop and reset; `MapService` + `TeleopService.assign_map` for method
switches, with the admission rule and the loop's blending), and reads the loop's own
snapshots. `server` is the only package that knows both sides.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.errors import ConflictError, NotFoundError, ServerError
from server.settings import Settings

log = logging.getLogger(__name__)


class TeleopAdapter:
    """`web.ports.TeleopPort` over `TeleopService` (and the loop's snapshot when it runs)."""

    def __init__(self, services: Any) -> None:
        self._services = services

    def _loop(self) -> Any:
        return self._services.runtime.loop or self._services.teleop.loop

    def snapshot(self) -> Any:
        loop = self._loop()
        if loop is not None:
            return loop.snapshot()
        return _snapshot_of_state(self._services.teleop.state())

    def yield_to_loop(self) -> None:
        loop = self._loop()
        if loop is not None:
            loop.yield_to_ticks()

    def set_primary_target(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        self._services.teleop.set_primary_target(
            [float(v) for v in position], [float(v) for v in wxyz], source="ui"
        )

    def operator_target(self) -> tuple[np.ndarray, np.ndarray] | None:
        target = self._services.teleop.state().primary_target
        if target is None:
            return None
        wxyz = target.wxyz if target.wxyz is not None else (1.0, 0.0, 0.0, 0.0)
        return np.asarray(target.position, dtype=float), np.asarray(wxyz, dtype=float)

    def engage(self) -> None:
        self._services.teleop.engage()

    def disengage(self) -> None:
        self._services.teleop.disengage()

    def estop(self) -> None:
        self._services.teleop.estop()

    def reset(self) -> None:
        self._services.teleop.reset()

    def set_gripper(self, robot: str, closure: float) -> None:
        loop = self._loop()
        if loop is None:
            raise ConflictError("gripper: no control loop runs (start with --loop)", code="no_loop")
        if self._services.teleop.state().estop:
            raise ConflictError(
                "e-stop is active: reset before moving grippers", code="estop_active"
            )
        loop.set_gripper(robot, float(closure))


class MapAdapter:
    """`web.ports.MapPort` over `MapService` and `TeleopService.assign_map`."""

    def __init__(self, services: Any) -> None:
        self._services = services

    def methods(self) -> tuple[str, ...]:
        from server.services.maps import methods

        return methods()

    def active(self, follower: str) -> Any:
        from web.ports import ActiveMap

        map_id = self._services.teleop.assignments().get(follower)
        if map_id is None:
            return None
        record = self._services.maps.get(map_id)
        return ActiveMap(
            follower=follower,
            method=record.method,
            map=self._services.maps.get_map(map_id),
            map_id=map_id,
            report=record.report,
            quality=record.quality,
        )

    def refit(self, follower: str, method: str) -> Any:
        """Switch `follower` to a `method` map between the same two workspaces as its current
        map (or the robots' first workspaces): a fresh stored map of that method is reused,
        otherwise one is fitted. Blocking (fits take seconds): the UI calls it off-thread."""
        primary_ws, follower_ws = self._workspaces(follower)
        maps = self._services.maps
        fresh = [
            r
            for r in maps.list(primary=primary_ws, follower=follower_ws)
            if r.method == method and not r.stale
        ]
        record = fresh[-1] if fresh else maps.create(primary_ws, follower_ws, method)
        self._services.teleop.assign_map(follower, record.id)
        active = self.active(follower)
        if active is None:
            raise ServerError(f"follower {follower!r}: map {record.id} was not assigned")
        return active

    def _workspaces(self, follower: str) -> tuple[str, str]:
        teleop, maps = self._services.teleop, self._services.maps
        map_id = teleop.assignments().get(follower)
        if map_id is not None:
            try:
                record = maps.get(map_id)
                return record.primary, record.follower
            except NotFoundError:
                pass
        primary = teleop.primary_robot()
        by_robot: dict[str, list[str]] = {}
        for ws in self._services.workspaces.list():
            by_robot.setdefault(ws.robot, []).append(ws.name)
        if not by_robot.get(primary):
            raise NotFoundError(f"primary robot {primary!r} has no workspace", field="primary")
        if not by_robot.get(follower):
            raise NotFoundError(f"follower robot {follower!r} has no workspace", field="follower")
        return by_robot[primary][0], by_robot[follower][0]


@dataclass(frozen=True)
class _RobotView:
    role: str
    map_id: Any
    target_position: Any
    target_wxyz: Any
    actual_position: Any
    actual_wxyz: Any
    joint_positions: Any
    speed_mps: float
    limited: bool
    tracking_error_m: float
    fault: str | None = None


@dataclass(frozen=True)
class _SnapshotView:
    """A `LoopSnapshot`-shaped view of the teleop state when no loop runs."""

    engaged: bool
    estop: bool
    fault: str | None
    rate_hz: float
    tick_p99_ms: float
    deadline_misses: int
    stamp_s: float
    seq: int
    robots: dict[str, _RobotView] = field(default_factory=dict)


def _snapshot_of_state(state: Any) -> _SnapshotView:
    robots = {}
    for name, rs in state.robots.items():
        target = rs.target
        actual = rs.actual
        robots[name] = _RobotView(
            role=rs.role,
            map_id=rs.map_id,
            target_position=None if target is None else np.asarray(target.position),
            target_wxyz=None if target is None or target.wxyz is None else np.asarray(target.wxyz),
            actual_position=None if actual is None else np.asarray(actual.position),
            actual_wxyz=None if actual is None or actual.wxyz is None else np.asarray(actual.wxyz),
            joint_positions=None if rs.joint_positions is None else np.asarray(rs.joint_positions),
            speed_mps=math.nan if rs.speed_mps is None else float(rs.speed_mps),
            limited=bool(rs.limited),
            tracking_error_m=math.nan,
            fault=getattr(rs, "fault", None),
        )
    loop = state.loop
    return _SnapshotView(
        engaged=bool(state.engaged),
        estop=bool(state.estop),
        fault=state.fault
        if state.fault is not None
        else ("no control loop" if loop is None else None),
        rate_hz=math.nan if loop is None else loop.rate_hz,
        tick_p99_ms=math.nan if loop is None else loop.tick_p99_ms,
        deadline_misses=0 if loop is None else loop.deadline_misses,
        stamp_s=float(state.stamp_s),
        seq=int(state.seq),
        robots=robots,
    )


def ui_config(settings: Settings, cell: Any = None) -> Any:
    """`web.UIConfig` from the settings and the cell (the gizmo moves in the primary's box).
    Viser binds to loopback only: browsers reach it through the login proxy on the REST port
    (`/ui/`, server/ui_proxy.py)."""
    from web import UIConfig

    control = settings.control
    box = (
        None
        if cell is None
        else cell.primary.box_or(control.workspace_lo_m, control.workspace_hi_m)
    )
    return UIConfig(
        host="127.0.0.1",
        port=settings.ui_port,
        workspace_lo_m=tuple(control.workspace_lo_m) if box is None else box.lo_m,
        workspace_hi_m=tuple(control.workspace_hi_m) if box is None else box.hi_m,
        gradient_cap=max(settings.control.max_gradient, 1.5),
    )


def start_ui(settings: Settings, services: Any) -> Any:
    """Start the operator UI on `settings.ui_port`; returns it (`.url`, `.stop()`)."""
    from server.settings import cell_of
    from web import OperatorUI

    cell = services.runtime.cell if services.runtime.cell is not None else cell_of(settings)
    from server.recording.ui_port import RecordAdapter

    recorder = RecordAdapter(services.recordings) if services.recordings is not None else None
    ui = OperatorUI(
        ui_config(settings, cell),
        cell,
        TeleopAdapter(services),
        MapAdapter(services),
        recorder=recorder,
    ).start()
    log.info("operator UI on %s", ui.url)
    return ui
