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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.thread_priority import raise_heartbeat_priority
from web.access import TabAccess
from web.command_panel import CommandPanel
from web.config import UIConfig
from web.control import ControlArbiter, ControlState
from web.errors import UIError
from web.follower_maps import FollowerMaps
from web.lattice import Lattice
from web.meshes import CellMeshes, cell_meshes
from web.ports import MapPort, TeleopPort
from web.posing import CellPoser
from web.record_panel import RecordPanel
from web.scene_view import KEYPOINT_COLOURS, SceneView, keypoint_colour
from web.status_panel import StatusReadout
from web.target_posing import TargetPosing
from web.widgets import WidgetStates, widget_states

if TYPE_CHECKING:
    import mujoco
    import viser

    from sim import CellConfig

log = logging.getLogger(__name__)

# The scene's colour helpers stay importable from here.
__all__ = ["KEYPOINT_COLOURS", "OperatorUI", "UIStats", "keypoint_colour"]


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


class OperatorUI:
    """The operator UI for one cell: the composition root of its parts.

    config: where to serve and how to draw; cell: the `sim.CellConfig` being driven;
    teleop, maps: the ports (see `web.ports`); model: the compiled MjModel to draw (built
    from the cell with `sim.build_model` when None). `maps` may be None: no method panel.

    Parts (each owns its widgets in every tab): `commands` (web/command_panel.py), `targets`
    (web/target_posing.py), `follower_maps` (web/follower_maps.py), `status`
    (web/status_panel.py), `record_panel` (web/record_panel.py), `access` (web/access.py),
    and the shared `SceneView` (web/scene_view.py), built at start.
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
        self.cell = cell
        self.teleop = teleop
        self.maps = maps
        self.control = ControlArbiter()
        self.stats = UIStats()
        self._model = model
        self._meshes: CellMeshes | None = None
        self._scene: SceneView | None = None
        self._server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._beat_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._worker: ThreadPoolExecutor | None = None
        self._lock = threading.RLock()
        self._clients: dict[int, Any] = {}
        self._shown: dict[int, WidgetStates] = {}
        self._snapshot: Any = None
        self._saved_switch_s: float | None = None
        self._T_world_ws = {arm.name: np.asarray(arm.T_world_workspace) for arm in cell.arms}
        # Who each tab is, once a login proxy attaches.
        self.access = TabAccess(self.control, lambda: self.server, self._notify)
        self.commands = CommandPanel(
            cell,
            teleop,
            self.control,
            self.access,
            engage=self._engage,
            notify=self._notify,
            refreshed=self._refresh_now,
        )
        self.targets = TargetPosing(
            cell,
            config,
            teleop,
            self._T_world_ws,
            snapshot=lambda: self._snapshot,
            run=self.commands.run,
            may_command=self.control.may_command,
            owner_gone=lambda: self.control.state.owner is None,
            notify=self._notify,
        )
        self.follower_maps = FollowerMaps(
            cell,
            config,
            maps,
            self._T_world_ws,
            may_command=self.control.may_command,
            notify=self._notify,
            refreshed=self._refresh_now,
            record=lambda cid, what: self.access.record(cid, what),
        )
        self.status = StatusReadout()
        # The record button, when a `RecordPort` is given.
        self.record_panel = RecordPanel(recorder, self._notify) if recorder is not None else None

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
        poser = CellPoser(
            model, self._meshes, {arm.name: tuple(arm.joint_names) for arm in self.cell.arms}
        )
        pause = getattr(self.teleop, "yield_to_loop", None)
        self._scene = SceneView(self.cell, self._meshes, poser, self._T_world_ws, pause)
        self._stop.clear()
        if self.config.gil_switch_interval_s is not None:
            self._saved_switch_s = sys.getswitchinterval()
            sys.setswitchinterval(self.config.gil_switch_interval_s)
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ui-worker")
        self._server = viser.ViserServer(
            host=self.config.host, port=self.config.port, verbose=False
        )
        try:
            self._scene.build(self._server)
            self._server.on_client_connect(self._on_connect)
            self._server.on_client_disconnect(self._on_disconnect)
            self.control.on_change(self._on_control_change)
            self.follower_maps.start(self._worker)
            self._thread = threading.Thread(target=self._run, name="ui-pose", daemon=True)
            self._thread.start()
            self._beat_thread = threading.Thread(
                target=self._beat, name="ui-heartbeat", daemon=True
            )
            self._beat_thread.start()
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
        if self._beat_thread is not None:
            self._beat_thread.join(timeout=5.0)
            self._beat_thread = None
        self.follower_maps.stop()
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

    # ----------------------------------------------------------------- tabs

    def _on_connect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        if not self.access.admit(cid):
            return
        with self._lock:
            self._clients[cid] = client
        try:
            self._build_tab(client)
        except Exception:  # a tab that closes while its GUI is built
            log.exception("ui: building the panel of client %s failed", cid)
        driving = [
            *self.commands.driving_widgets(cid),
            *self.targets.driving_widgets(cid),
            *self.follower_maps.driving_widgets(cid),
        ]
        self.access.connected(client, driving)
        self.control.connect(cid)
        self._refresh_tab(cid, self._snapshot, force=True)

    def _build_tab(self, client: viser.ClientHandle) -> None:
        """One tab's GUI, in order: the parts add their widgets where they are put here."""
        gui = client.gui
        # The e-stop lives in its own floating window, so scrolling or collapsing the control
        # panel never hides it.
        safety = gui.add_panel()
        with safety.add_tab("Safety"):
            self.commands.build_estop(client)
            self.status.build_safety(client)
        safety.float(x=15, y=-15, width=260, height=130)
        self.commands.build_control(client)
        with gui.add_folder("Drive"):
            self.commands.build_drive(client)
            self.targets.build_fields(client)
        self.follower_maps.build(client)
        self.status.build_status(client)
        self.targets.build_gizmo(client)
        if self.record_panel is not None:
            self.record_panel.build(client)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        with self._lock:
            self._clients.pop(cid, None)
            self._shown.pop(cid, None)
        for part in (self.commands, self.targets, self.follower_maps, self.status):
            part.forget(cid)
        self.access.disconnected(cid)
        self.control.disconnect(cid)
        if self.record_panel is not None:
            self.record_panel.forget(cid)

    def _on_control_change(self, state: ControlState) -> None:
        for cid in self._tab_ids():
            self._refresh_tab(cid, self._snapshot, force=True)

    def _tab_ids(self) -> list[int]:
        with self._lock:
            return list(self._clients)

    def _notify(self, cid: int, title: str, body: str, *, error: bool = True) -> None:
        client = self._clients.get(cid)
        if client is None:
            return
        try:
            client.add_notification(
                title, body, auto_close_seconds=6.0, color="red" if error else "blue"
            )
        except Exception:  # the tab went away meanwhile
            log.debug("ui: notification to %s dropped", cid)

    def _engage(self) -> None:
        self.teleop.engage()
        self.targets.hold()

    # ----------------------------------------------------------------- what tests read
    # (the rest through the parts: `ui.commands.take(cid)`, `ui.follower_maps.fitting()`)

    def gizmo(self, client_id: int) -> Any:
        """The transform gizmo shown to tab `client_id` (None for an unknown tab)."""
        return self.targets.gizmo(client_id)

    def lattice(self, follower: str) -> Lattice | None:
        """The cached lattice of the follower's active map (None until computed)."""
        return self.follower_maps.lattice(follower)

    def lattice_shown(self, client_id: int, follower: str) -> bool:
        """Whether tab `client_id` currently draws the follower's warped lattice."""
        return self.follower_maps.lattice_shown(client_id, follower)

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
                    if self._scene is not None:
                        self._scene.pose(snap, also=self.targets.sync_gizmos)
                    dt = time.perf_counter() - t0
                    self.stats.pose_ticks += 1
                    self.stats.pose_s_total += dt
                    self.stats.pose_s_max = max(self.stats.pose_s_max, dt)
                if tick % status_every == 0:
                    self._refresh_all(snap)
                    self.follower_maps.watch(snap)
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

    def _beat(self) -> None:
        # Its own thread: posing the scene takes milliseconds to tens of them on a loaded
        # machine, and a heartbeat queued behind it for the watchdog's 0.2 s stops the arms
        # under the operator's hand.
        raise_heartbeat_priority()
        period = 1.0 / self.config.pose_rate_hz
        while not self._stop.wait(period):
            try:
                self.targets.heartbeat(self.teleop.snapshot())
            except Exception:
                self.stats.errors += 1
                if self.stats.errors <= 5 or self.stats.errors % 100 == 0:
                    log.exception("ui: heartbeat failed")

    # ----------------------------------------------------------------- refreshing

    def _refresh_now(self) -> None:
        try:
            snap = self.teleop.snapshot()
        except Exception:
            snap = self._snapshot
        self._snapshot = snap
        self._refresh_all(snap)

    def _refresh_all(self, snap: Any) -> None:
        text = self.status.text(snap)
        for cid in self._tab_ids():
            self._refresh_tab(cid, snap, status_text=text)
        if self.record_panel is not None:
            self.record_panel.refresh()

    def _refresh_tab(
        self, cid: int, snap: Any, *, force: bool = False, status_text: str | None = None
    ) -> None:
        if not self.commands.built(cid) or not self.status.built(cid):
            return
        widgets = widget_states(
            holds_control=self.control.state.holds(cid),
            engaged=bool(snap.engaged) if snap is not None else False,
            estop=bool(snap.estop) if snap is not None else False,
            fault=snap.fault if snap is not None else "no snapshot",
            fitting=bool(self.follower_maps.fitting()),
        )
        changed = force or widgets != self._shown.get(cid)
        self.commands.show(cid, widgets if changed else None)
        if changed:
            self.targets.enable(cid, widgets.target)
            self.follower_maps.enable(cid, widgets.method)
            self._shown[cid] = widgets
        if snap is not None:
            self.status.show(cid, snap, status_text)
            self.targets.show_field(cid)
