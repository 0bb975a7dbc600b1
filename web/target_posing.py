"""The operator UI's primary target: each tab's gizmo, typed target field and nudge buttons,
and the heartbeat that keeps the UI's own target alive while engaged.

A part of `web.ui.OperatorUI`. Targets are in the primary's workspace frame (what the teleop
port takes); the gizmo lives in the world, so its poses go through T_world_ws.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapping.errors import ReplicaError
from web.posing import invert, transform_points, transform_wxyz
from web.scene_view import all_finite
from web.tabs import Tabs

log = logging.getLogger("web.ui")

NUDGES: dict[str, tuple[float, float, float]] = {
    "-x": (-1, 0, 0),
    "+x": (1, 0, 0),
    "-y": (0, -1, 0),
    "+y": (0, 1, 0),
    "-z": (0, 0, -1),
    "+z": (0, 0, 1),
}

Pose = tuple[np.ndarray, np.ndarray]


@dataclass
class _TabTarget:
    """One tab's target widgets and drag state."""

    client: Any
    target: Any = None
    nudge: Any = None
    gizmo: Any = None
    dragging: bool = False
    last_notice_s: float = 0.0
    gizmo_pose: tuple[tuple[float, ...], tuple[float, ...]] | None = None


class TargetPosing:
    """The primary target as the tabs pose it.

    teleop: the `TeleopPort`; snapshot(): the UI's latest snapshot (for the gripper's actual
    pose before any target); run(cid, what, action): a command gated like every other (the
    command panel's); may_command(cid), owner_gone(): whether tab cid drives, whether nobody
    does; notify(cid, title, body): tell a tab.
    """

    def __init__(
        self,
        cell: Any,
        config: Any,
        teleop: Any,
        T_world_ws: dict[str, np.ndarray],
        *,
        snapshot: Callable[[], Any],
        run: Callable[..., bool],
        may_command: Callable[[int], bool],
        owner_gone: Callable[[], bool],
        notify: Callable[..., None],
    ) -> None:
        self.cell = cell
        self.config = config
        self.teleop = teleop
        self._T_world = T_world_ws[cell.primary.name]
        self._T_ws = invert(self._T_world)
        self._snapshot = snapshot
        self._run = run
        self._may_command = may_command
        self._owner_gone = owner_gone
        self._notify = notify
        self._tabs = Tabs(_TabTarget)
        self._ui_target: Pose | None = None
        # A heartbeat reads the UI's target, compares and re-sends it; a tab's send sets a new
        # one. Without the lock a heartbeat could re-send the old target just after a nudge,
        # then take the nudge for another source and stop: the nudge lost.
        self._send_lock = threading.Lock()

    # ----------------------------------------------------------------- building

    def build_fields(self, client: Any) -> None:
        """The typed target and the nudge buttons (in the tab's current GUI container)."""
        gui = client.gui
        cid = client.client_id
        tab = self._tabs.of(client)
        tab.target = gui.add_vector3(
            "Target (m)", initial_value=(0.0, 0.0, 0.0), step=0.001, disabled=True
        )
        tab.target.on_update(lambda e: self._typed_target(cid, e))
        # Viser cannot disable a button group: it is hidden from tabs that watch.
        tab.nudge = gui.add_button_group("Nudge", tuple(NUDGES), visible=False)
        tab.nudge.on_click(lambda e: self._nudge(cid, e.target.value))

    def build_gizmo(self, client: Any) -> None:
        """The tab's own transform gizmo on the primary target."""
        cid = client.client_id
        tab = self._tabs.of(client)
        tab.gizmo = client.scene.add_transform_controls(
            "/primary/gizmo",
            scale=0.25,
            depth_test=False,
            disable_axes=True,
            disable_sliders=True,
            disable_rotations=True,
        )
        tab.gizmo.on_update(lambda e: self._gizmo_event(cid, e))

    def forget(self, cid: int) -> None:
        self._tabs.forget(cid)

    def driving_widgets(self, cid: int) -> list[Any]:
        tab = self._tabs.get(cid)
        return [] if tab is None else [w for w in (tab.target, tab.nudge) if w is not None]

    def gizmo(self, cid: int) -> Any:
        tab = self._tabs.get(cid)
        return None if tab is None else tab.gizmo

    # ----------------------------------------------------------------- showing

    def enable(self, cid: int, enabled: bool) -> None:
        """Unlock tab cid's target field, nudges and gizmo (or lock them)."""
        tab = self._tabs.get(cid)
        if tab is None:
            return
        if tab.target is not None:
            tab.target.disabled = not enabled
        if tab.nudge is not None:
            tab.nudge.visible = enabled
        if tab.gizmo is not None:
            tab.gizmo.disable_axes = not enabled
            tab.gizmo.disable_sliders = not enabled
            tab.gizmo.disable_rotations = not enabled

    def show_field(self, cid: int) -> None:
        """Show where the target is in tab cid's field (unless it is dragging)."""
        tab = self._tabs.get(cid)
        if tab is None or tab.target is None or tab.dragging:
            return
        current = self.current_target()
        if current is not None:
            shown = np.asarray(tab.target.value, dtype=float)
            if not np.allclose(shown, current[0], atol=5e-4):
                tab.target.value = tuple(float(v) for v in np.round(current[0], 4))

    def sync_gizmos(self) -> None:
        """Put every tab's gizmo (but one being dragged) on the current target."""
        current = self.current_target()
        if current is None:
            return
        p = transform_points(self._T_world, current[0])
        q = transform_wxyz(self._T_world, current[1])
        pose = (tuple(np.round(p, 6)), tuple(np.round(q, 6)))
        for tab in self._tabs.all():
            if tab.gizmo is None or tab.dragging or tab.gizmo_pose == pose:
                continue
            tab.gizmo.position = p
            tab.gizmo.wxyz = q
            tab.gizmo_pose = pose

    # ----------------------------------------------------------------- the target

    def current_target(self) -> Pose | None:
        """Where the primary target is: the operator's last target, else (before any) the
        primary gripper's actual pose; None when neither is known."""
        try:
            target = self.teleop.operator_target()
        except Exception:
            target = None
        if target is not None:
            p, q = np.asarray(target[0], float), np.asarray(target[1], float)
            if all_finite(p) and all_finite(q):
                return p, q
        snap = self._snapshot()
        robot = None if snap is None else snap.robots.get(self.cell.primary.name)
        if robot is None or not (
            all_finite(robot.actual_position) and all_finite(robot.actual_wxyz)
        ):
            return None
        return np.asarray(robot.actual_position, float), np.asarray(robot.actual_wxyz, float)

    def send(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Send a target for the tab holding control; it is then kept alive (`heartbeat`)."""
        with self._send_lock:
            self.teleop.set_primary_target(position, wxyz)
            self._ui_target = (np.array(position, float), np.array(wxyz, float))

    def hold(self) -> None:
        """Make where the target is now the UI's own target (on engage)."""
        current = self.current_target()
        if current is not None:
            self.send(*current)

    def heartbeat(self, snap: Any) -> None:
        """Re-send the UI's own target while engaged: the loop's watchdog stops the arms when
        the primary target goes quiet, and a gizmo held still sends nothing. Only while a tab
        holds control and nobody else (REST, stream) has moved the target since."""
        with self._send_lock:
            self._beat(snap)

    def _beat(self, snap: Any) -> None:
        mine = self._ui_target
        if mine is None or not self.config.heartbeat:
            return
        if self._owner_gone():
            self._ui_target = None
            return
        if snap is None or not snap.engaged or snap.estop:
            return
        current = self.teleop.operator_target()
        if current is None or not (
            np.allclose(current[0], mine[0], atol=1e-9) and np.allclose(current[1], mine[1])
        ):
            self._ui_target = None  # another source drives now
            return
        try:
            self.teleop.set_primary_target(mine[0], mine[1])
        except ReplicaError as exc:
            log.info("ui: heartbeat target refused: %s", exc)
            self._ui_target = None

    # ----------------------------------------------------------------- tab events

    def _nudge(self, cid: int, choice: str) -> None:
        current = self.current_target()
        if current is None:
            self._notify(cid, "nudge failed", "No snapshot from the loop yet.")
            return
        step = np.asarray(NUDGES[choice], dtype=float) * self.config.nudge_step_m
        position, wxyz = current
        self._run(cid, f"nudge {choice}", lambda: self.send(position + step, wxyz))

    def _typed_target(self, cid: int, event: Any) -> None:
        if event.client_id is None:  # our own refresh of the field
            return
        current = self.current_target()
        if current is None:
            return
        position = np.asarray(event.target.value, dtype=float)
        if np.allclose(position, current[0], atol=1e-6):
            return
        self._run(cid, "target", lambda: self.send(position, current[1]))

    def _gizmo_event(self, cid: int, event: Any) -> None:
        tab = self._tabs.get(cid)
        if tab is None:
            return
        if event.phase == "start":
            tab.dragging = True
            return
        if event.phase == "end":
            tab.dragging = False
            tab.gizmo_pose = None  # re-sync with the loop's target at the next tick
        if not self._may_command(cid):
            tab.gizmo_pose = None
            self._notify(cid, "target refused", "Take control first: another tab drives.")
            return
        position = transform_points(self._T_ws, np.asarray(event.target.position, dtype=float))
        wxyz = transform_wxyz(self._T_ws, np.asarray(event.target.wxyz, dtype=float))
        try:
            self.send(position, wxyz)
        except ReplicaError as exc:
            tab.gizmo_pose = None
            if event.phase != "update" or not tab.dragging:
                self._notify(cid, "target refused", str(exc))
            else:
                self._notify_throttled(tab, str(exc))

    def _notify_throttled(self, tab: _TabTarget, message: str) -> None:
        now = time.monotonic()
        if now - tab.last_notice_s > 2.0:
            tab.last_notice_s = now
            self._notify(tab.client.client_id, "target refused", message)
