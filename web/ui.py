"""The Viser operator UI: the cell in 3D, the primary gizmo, follower targets, maps, controls.

Threads: Viser runs its own event loop and calls our callbacks from its thread pool; the UI
keeps one thread of its own that reads the loop's snapshot at `pose_rate_hz` and re-poses the
scene, and one worker that fits maps and computes lattices (slow work never runs on the
posing thread). Nothing here touches the control loop's internals: commands go through the
ports, state comes from snapshots.

Scene (shared by every tab): arm meshes, keypoint spheres and labels, the primary target
frame, follower target frames and a faint line from each to its arm's actual gripper.
Per tab: the GUI, the transform gizmo (only the tab holding control can drag it) and the
warped lattices (a view toggle, free for every tab).
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from mapping.errors import ReplicaError
from web.access import TabAccess
from web.config import UIConfig
from web.control import ControlArbiter, ControlState
from web.errors import UIError
from web.follower_maps import FollowerMaps
from web.lattice import Lattice
from web.meshes import CellMeshes, cell_meshes
from web.ports import ActiveMap, MapPort, TeleopPort
from web.posing import CellPoser, invert, transform_points, transform_wxyz
from web.record_panel import RecordPanel
from web.scene_view import KEYPOINT_COLOURS, SceneView, all_finite, keypoint_colour
from web.status import control_markdown, loop_state, report_markdown, status_markdown
from web.widgets import (
    WidgetStates,
    label_of,
    method_choices,
    widget_states,
)

if TYPE_CHECKING:
    import mujoco
    import viser

    from sim import CellConfig

log = logging.getLogger(__name__)

# The scene's colour helpers stay importable from here.
__all__ = ["KEYPOINT_COLOURS", "OperatorUI", "UIStats", "keypoint_colour"]

NUDGES: dict[str, tuple[float, float, float]] = {
    "-x": (-1, 0, 0),
    "+x": (1, 0, 0),
    "-y": (0, -1, 0),
    "+y": (0, 1, 0),
    "-z": (0, 0, -1),
    "+z": (0, 0, 1),
}


@dataclass
class UIStats:
    """Counters of the posing thread (read by tests and the loop-rate benchmark)."""

    pose_ticks: int = 0
    pose_s_total: float = 0.0
    pose_s_max: float = 0.0
    errors: int = 0

    @property
    def pose_ms_mean(self) -> float:
        return 1e3 * self.pose_s_total / self.pose_ticks if self.pose_ticks else math.nan


@dataclass
class _Panel:
    """One tab's GUI handles and view state."""

    client: Any
    banner: Any = None
    take: Any = None
    release: Any = None
    engage: Any = None
    disengage: Any = None
    reset: Any = None
    estop: Any = None
    safety: Any = None
    gripper_open: Any = None
    gripper_close: Any = None
    target: Any = None
    nudge: Any = None
    status: Any = None
    gizmo: Any = None
    dragging: bool = False
    last_notice_s: float = 0.0
    gizmo_pose: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    methods: dict[str, Any] = field(default_factory=dict)
    reports: dict[str, Any] = field(default_factory=dict)
    lattice_boxes: dict[str, Any] = field(default_factory=dict)
    lattices: dict[str, Any] = field(default_factory=dict)
    shown: WidgetStates | None = None


class OperatorUI(SceneView, FollowerMaps):
    """The operator UI for one cell.

    config: where to serve and how to draw; cell: the `sim.CellConfig` being driven;
    teleop, maps: the ports (see `web.ports`); model: the compiled MjModel to draw (built
    from the cell with `sim.build_model` when None). `maps` may be None: no method panel.
    """

    def __init__(
        self,
        config: UIConfig,
        cell: CellConfig,
        teleop: TeleopPort,
        maps: MapPort | None = None,
        *,
        model: mujoco.MjModel | None = None,
        recorder: Any = None,
    ) -> None:
        self.config = config
        # The record button (web/record_panel.py), when a `RecordPort` is given.
        self.record_panel = RecordPanel(recorder, self._notify) if recorder is not None else None
        self.cell = cell
        self.teleop = teleop
        self.maps = maps
        self.control = ControlArbiter()
        self.access = TabAccess(self)  # who each tab is, once a login proxy attaches
        self.stats = UIStats()
        self._model = model
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._worker: ThreadPoolExecutor | None = None
        self._lock = threading.RLock()
        self._panels: dict[int, _Panel] = {}
        self._choices = method_choices(maps.methods()) if maps is not None else ()
        self._active: dict[str, ActiveMap | None] = {}
        self._fitting: dict[str, str] = {}
        self._lattice_cache: dict[tuple[str, int], Lattice] = {}
        self._lattice_jobs: dict[tuple[str, int], Future] = {}
        self._snapshot: Any = None
        self._meshes: CellMeshes | None = None
        self._poser: CellPoser | None = None
        self._asset_nodes: dict[str, Any] = {}
        self._static_posed: set[str] = set()
        self._follower_nodes: dict[str, tuple[Any, Any]] = {}
        self._primary_frame: Any = None
        self._map_ids: dict[str, Any] = {}
        self._ui_target: tuple[np.ndarray, np.ndarray] | None = None
        self._pushed: dict[str, Any] = {}
        self._saved_switch_s: float | None = None
        self._T_world_ws = {arm.name: np.asarray(arm.T_world_workspace) for arm in cell.arms}
        self._T_ws_world = {name: invert(T) for name, T in self._T_world_ws.items()}

    # ----------------------------------------------------------------- lifecycle

    @property
    def url(self) -> str:
        if self._server is None:
            raise UIError("url: the UI is not started")
        return f"http://{self.config.host}:{self._server.get_port()}"

    @property
    def port(self) -> int:
        if self._server is None:
            raise UIError("port: the UI is not started")
        return int(self._server.get_port())

    @property
    def server(self) -> viser.ViserServer:
        if self._server is None:
            raise UIError("server: the UI is not started")
        return self._server

    def start(self) -> OperatorUI:
        """Serve the UI and start posing; returns self. Raises UIError when already running."""
        if self._server is not None:
            raise UIError("start: the UI is already running")
        import viser

        model = self._model
        if model is None:
            from sim import build_model

            model = build_model(self.cell)
            self._model = model
        self._meshes = cell_meshes(model, max_faces=self.config.mesh_max_faces)
        self._poser = CellPoser(
            model, self._meshes, {arm.name: tuple(arm.joint_names) for arm in self.cell.arms}
        )
        self._stop.clear()
        if self.config.gil_switch_interval_s is not None:
            self._saved_switch_s = sys.getswitchinterval()
            sys.setswitchinterval(self.config.gil_switch_interval_s)
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ui-worker")
        self._server = viser.ViserServer(
            host=self.config.host, port=self.config.port, verbose=False
        )
        try:
            self._build_scene()
            self._server.on_client_connect(self._on_connect)
            self._server.on_client_disconnect(self._on_disconnect)
            self.control.on_change(self._on_control_change)
            if self.maps is not None:
                for follower in self.cell.followers:
                    self._active[follower.name] = self._call_quietly(
                        lambda f=follower.name: self.maps.active(f)  # type: ignore[union-attr]
                    )
            self._thread = threading.Thread(target=self._run, name="ui-pose", daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop posing, the worker and the Viser server. Idempotent, bounded in time."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)
            self._worker = None
        if self._server is not None:
            server, self._server = self._server, None
            server.stop()
        if self._saved_switch_s is not None:
            sys.setswitchinterval(self._saved_switch_s)
            self._saved_switch_s = None

    def __enter__(self) -> OperatorUI:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------- clients

    def _on_connect(self, client: viser.ClientHandle) -> None:
        if not self.access.admit(client.client_id):
            return
        panel = _Panel(client=client)
        with self._lock:
            self._panels[client.client_id] = panel
        try:
            self._build_panel(panel)
        except Exception:  # a tab that closes while its GUI is built
            log.exception("ui: building the panel of client %s failed", client.client_id)
        self.access.connected(panel)
        self.control.connect(client.client_id)
        self._refresh_panel(panel, self._snapshot, force=True)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._panels.pop(client.client_id, None)
        self.access.disconnected(client.client_id)
        self.control.disconnect(client.client_id)
        if self.record_panel is not None:
            self.record_panel.forget(client.client_id)

    def _build_panel(self, panel: _Panel) -> None:
        client = panel.client
        gui = client.gui
        cid = client.client_id
        # The e-stop lives in its own floating window, so scrolling or collapsing the control
        # panel never hides it.
        safety = gui.add_panel()
        with safety.add_tab("Safety"):
            panel.estop = gui.add_button("E-STOP", color="red", hint="Stop every arm now")
            panel.safety = gui.add_markdown("")
        safety.float(x=15, y=-15, width=260, height=130)
        panel.estop.on_click(
            lambda _e: self._command(cid, "estop", self.teleop.estop, any_tab=True)
        )
        panel.banner = gui.add_markdown(control_markdown(self.control.state, cid))
        panel.take = gui.add_button("Take control", color="blue")
        panel.take.on_click(lambda _e: self._take(cid))
        panel.release = gui.add_button("Release control", disabled=True)
        panel.release.on_click(lambda _e: self.access.release(cid))
        with gui.add_folder("Drive"):
            panel.engage = gui.add_button("Engage", color="green", disabled=True)
            panel.engage.on_click(lambda _e: self._command(cid, "engage", self._engage))
            panel.disengage = gui.add_button("Disengage", disabled=True)
            panel.disengage.on_click(
                lambda _e: self._command(cid, "disengage", self.teleop.disengage)
            )
            panel.reset = gui.add_button("Reset", disabled=True)
            panel.reset.on_click(lambda _e: self._command(cid, "reset", self.teleop.reset))
            panel.gripper_open = gui.add_button("Open gripper", disabled=True)
            panel.gripper_open.on_click(lambda _e: self._gripper(cid, "Open"))
            panel.gripper_close = gui.add_button("Close gripper", disabled=True)
            panel.gripper_close.on_click(lambda _e: self._gripper(cid, "Close"))
            panel.target = gui.add_vector3(
                "Target (m)", initial_value=(0.0, 0.0, 0.0), step=0.001, disabled=True
            )
            panel.target.on_update(lambda e: self._typed_target(cid, e))
            # Viser cannot disable a button group: it is hidden from tabs that watch.
            panel.nudge = gui.add_button_group("Nudge", tuple(NUDGES), visible=False)
            panel.nudge.on_click(lambda e: self._nudge(cid, e.target.value))
        labels = [label for _m, label in self._choices]
        for follower in self.cell.followers:
            name = follower.name
            with gui.add_folder(f"Follower {name}"):
                if self.maps is not None and labels:
                    active = self._active.get(name)
                    initial = label_of(active.method) if active is not None else labels[0]
                    labels_here = [*labels, initial] if initial not in labels else labels
                    dropdown = gui.add_dropdown(
                        "Method", labels_here, initial_value=initial, disabled=True
                    )
                    dropdown.on_update(lambda e, f=name: self._method_picked(cid, f, e))
                    panel.methods[name] = dropdown
                panel.reports[name] = gui.add_markdown(report_markdown(self._active.get(name)))
                box = gui.add_checkbox("Warped lattice", initial_value=False)
                box.on_update(lambda e, f=name: self._lattice_toggled(cid, f, e.target.value))
                panel.lattice_boxes[name] = box
        with gui.add_folder("Status"):
            panel.status = gui.add_markdown("_waiting for the loop…_")
        panel.gizmo = client.scene.add_transform_controls(
            "/primary/gizmo",
            scale=0.25,
            depth_test=False,
            disable_axes=True,
            disable_sliders=True,
            disable_rotations=True,
        )
        panel.gizmo.on_update(lambda e: self._gizmo_event(cid, e))
        if self.record_panel is not None:
            self.record_panel.build(client)

    def _on_control_change(self, state: ControlState) -> None:
        with self._lock:
            panels = list(self._panels.values())
        for panel in panels:
            self._refresh_panel(panel, self._snapshot, force=True)

    def _take(self, cid: int) -> None:
        if not self.access.allows(cid, "take control"):
            return
        try:
            self.control.take(cid)
        except KeyError as exc:
            log.warning("ui: %s", exc)
            return
        self.access.record(cid, "take control")

    # ----------------------------------------------------------------- commands

    def _notify(self, cid: int, title: str, body: str, *, error: bool = True) -> None:
        panel = self._panels.get(cid)
        if panel is None:
            return
        try:
            panel.client.add_notification(
                title, body, auto_close_seconds=6.0, color="red" if error else "blue"
            )
        except Exception:  # the tab went away meanwhile
            log.debug("ui: notification to %s dropped", cid)

    def _command(self, cid: int, what: str, action: Any, *, any_tab: bool = False) -> bool:
        """Run a loop command for tab `cid` if it may; report refusals to that tab."""
        if not self.access.allows(cid, what):
            return False
        if not any_tab and not self.control.may_command(cid):
            self._notify(cid, f"{what} refused", "Take control first: another tab drives.")
            return False
        try:
            action()
        except ReplicaError as exc:
            self._notify(cid, f"{what} failed", str(exc))
            self.access.record(cid, what, outcome=f"failed: {exc}")
            return False
        except Exception as exc:
            log.exception("ui: %s failed", what)
            self._notify(cid, f"{what} failed", f"{type(exc).__name__}: {exc}")
            return False
        self.access.record(cid, what)
        self._refresh_now()
        return True

    def _gripper(self, cid: int, choice: str) -> None:
        closure = 1.0 if choice == "Close" else 0.0

        def act() -> None:
            for arm in self.cell.arms:
                self.teleop.set_gripper(arm.name, closure)

        self._command(cid, f"gripper {choice.lower()}", act)

    def _current_target(self) -> tuple[np.ndarray, np.ndarray] | None:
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
        snap = self._snapshot
        robot = None if snap is None else snap.robots.get(self.cell.primary.name)
        if robot is None or not (
            all_finite(robot.actual_position) and all_finite(robot.actual_wxyz)
        ):
            return None
        return np.asarray(robot.actual_position, float), np.asarray(robot.actual_wxyz, float)

    def _send_target(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Send a target for the tab holding control; it is then kept alive (see _heartbeat)."""
        self.teleop.set_primary_target(position, wxyz)
        self._ui_target = (np.array(position, float), np.array(wxyz, float))

    def _heartbeat(self, snap: Any) -> None:
        """Re-send the UI's own target while engaged: the loop's watchdog stops the arms when
        the primary target goes quiet, and a gizmo held still sends nothing. Only while a tab
        holds control and nobody else (REST, stream) has moved the target since."""
        mine = self._ui_target
        if mine is None or not self.config.heartbeat:
            return
        if self.control.state.owner is None:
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

    def _engage(self) -> None:
        self.teleop.engage()
        current = self._current_target()
        if current is not None:
            self._send_target(*current)

    def _nudge(self, cid: int, choice: str) -> None:
        current = self._current_target()
        if current is None:
            self._notify(cid, "nudge failed", "No snapshot from the loop yet.")
            return
        step = np.asarray(NUDGES[choice], dtype=float) * self.config.nudge_step_m
        position, wxyz = current
        self._command(cid, f"nudge {choice}", lambda: self._send_target(position + step, wxyz))

    def _typed_target(self, cid: int, event: Any) -> None:
        if event.client_id is None:  # our own refresh of the field
            return
        current = self._current_target()
        if current is None:
            return
        position = np.asarray(event.target.value, dtype=float)
        if np.allclose(position, current[0], atol=1e-6):
            return
        self._command(cid, "target", lambda: self._send_target(position, current[1]))

    def _gizmo_event(self, cid: int, event: Any) -> None:
        panel = self._panels.get(cid)
        if panel is None:
            return
        if event.phase == "start":
            panel.dragging = True
            return
        if event.phase == "end":
            panel.dragging = False
            panel.gizmo_pose = None  # re-sync with the loop's target at the next tick
        if not self.control.may_command(cid):
            panel.gizmo_pose = None
            self._notify(cid, "target refused", "Take control first: another tab drives.")
            return
        T = self._T_ws_world[self.cell.primary.name]
        position = transform_points(T, np.asarray(event.target.position, dtype=float))
        wxyz = transform_wxyz(T, np.asarray(event.target.wxyz, dtype=float))
        try:
            self._send_target(position, wxyz)
        except ReplicaError as exc:
            panel.gizmo_pose = None
            if event.phase != "update" or not panel.dragging:
                self._notify(cid, "target refused", str(exc))
            else:
                self._notify_throttled(panel, str(exc))

    def _notify_throttled(self, panel: _Panel, message: str) -> None:
        now = time.monotonic()
        if now - panel.last_notice_s > 2.0:
            panel.last_notice_s = now
            self._notify(panel.client.client_id, "target refused", message)

    def gizmo(self, client_id: int) -> Any:
        """The transform gizmo shown to tab `client_id` (None for an unknown tab)."""
        panel = self._panels.get(client_id)
        return None if panel is None else panel.gizmo

    # ----------------------------------------------------------------- posing

    def _run(self) -> None:
        period = 1.0 / self.config.pose_rate_hz
        status_every = max(1, round(self.config.pose_rate_hz / self.config.status_rate_hz))
        tick = 0
        last_seq: Any = object()
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                snap = self.teleop.snapshot()
                self._snapshot = snap
                if snap is not None and getattr(snap, "seq", None) != last_seq:
                    last_seq = snap.seq
                    t0 = time.perf_counter()
                    self._pose(snap)
                    dt = time.perf_counter() - t0
                    self.stats.pose_ticks += 1
                    self.stats.pose_s_total += dt
                    self.stats.pose_s_max = max(self.stats.pose_s_max, dt)
                self._heartbeat(snap)
                if tick % status_every == 0:
                    self._refresh_all(snap)
                    self._watch_maps(snap)
            except Exception:
                self.stats.errors += 1
                if self.stats.errors <= 5 or self.stats.errors % 100 == 0:
                    log.exception("ui: posing tick failed")
            tick += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (a slow tick): do not try to catch up
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def _call_quietly(self, fn: Any) -> Any:
        try:
            return fn()
        except Exception:
            log.exception("ui: call failed")
            return None

    # ----------------------------------------------------------------- panels

    def _refresh_now(self) -> None:
        try:
            snap = self.teleop.snapshot()
        except Exception:
            snap = self._snapshot
        self._snapshot = snap
        self._refresh_all(snap)

    def _refresh_all(self, snap: Any) -> None:
        with self._lock:
            panels = list(self._panels.values())
        text = status_markdown(snap) if snap is not None else "_waiting for the loop…_"
        for panel in panels:
            self._refresh_panel(panel, snap, status_text=text)
        if self.record_panel is not None:
            self.record_panel.refresh()

    def _refresh_panel(
        self, panel: _Panel, snap: Any, *, force: bool = False, status_text: str | None = None
    ) -> None:
        if panel.banner is None or panel.status is None:
            return
        cid = panel.client.client_id
        state = self.control.state
        engaged = bool(snap.engaged) if snap is not None else False
        estop = bool(snap.estop) if snap is not None else False
        fault = snap.fault if snap is not None else "no snapshot"
        widgets = widget_states(
            holds_control=state.holds(cid),
            engaged=engaged,
            estop=estop,
            fault=fault,
            fitting=bool(self._fitting),
        )
        panel.banner.content = control_markdown(state, cid)
        if force or widgets != panel.shown:
            panel.take.disabled = not widgets.take_control
            panel.release.disabled = not widgets.release_control
            panel.engage.disabled = not widgets.engage
            panel.disengage.disabled = not widgets.disengage
            panel.reset.disabled = not widgets.reset
            panel.estop.disabled = not widgets.estop
            panel.gripper_open.disabled = not widgets.gripper
            panel.gripper_close.disabled = not widgets.gripper
            panel.target.disabled = not widgets.target
            panel.nudge.visible = widgets.target
            for dropdown in panel.methods.values():
                dropdown.disabled = not widgets.method
            if panel.gizmo is not None:
                locked = not widgets.target
                panel.gizmo.disable_axes = locked
                panel.gizmo.disable_sliders = locked
                panel.gizmo.disable_rotations = locked
            panel.shown = widgets
        if snap is not None:
            panel.safety.content = f"**{loop_state(snap)}**" + (
                f" · {snap.fault}" if snap.fault else ""
            )
            panel.status.content = status_text if status_text is not None else status_markdown(snap)
            current = self._current_target()
            if current is not None and not panel.dragging:
                shown = np.asarray(panel.target.value, dtype=float)
                if not np.allclose(shown, current[0], atol=5e-4):
                    panel.target.value = tuple(float(v) for v in np.round(current[0], 4))
