"""The operator UI's follower maps: each follower panel's method pick (refits off the posing
thread), its report, and its warped lattice (computed once per map, drawn per tab); map
switches made elsewhere (REST) picked up from the loop's snapshots.

A part of `web.ui.OperatorUI`: it owns the follower folders of every tab, the active maps
and the lattices; the UI hands it the map port, the worker and how to tell a tab.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapping.errors import ReplicaError
from web.lattice import Lattice, warped_lattice
from web.ports import ActiveMap
from web.posing import transform_points
from web.status import report_markdown
from web.tabs import Tabs
from web.widgets import label_of, method_choices, method_from_label

log = logging.getLogger("web.ui")


@dataclass
class _TabMaps:
    """One tab's follower widgets."""

    client: Any
    methods: dict[str, Any] = field(default_factory=dict)
    reports: dict[str, Any] = field(default_factory=dict)
    lattice_boxes: dict[str, Any] = field(default_factory=dict)
    lattices: dict[str, Any] = field(default_factory=dict)


class FollowerMaps:
    """Method pick, report and lattice of every follower, in every tab.

    maps: the `MapPort` (None: reports and lattices only, no method pick); may_command(cid):
    whether tab cid may refit; notify(cid, title, body, error=True): tell a tab; refreshed():
    called when a fit starts or ends (the widgets' states follow `fitting()`); record(cid,
    what): the audit of a refit; worker: the UI's worker pool (fits and lattices).
    """

    def __init__(
        self,
        cell: Any,
        config: Any,
        maps: Any,
        T_world_ws: dict[str, np.ndarray],
        *,
        may_command: Callable[[int], bool],
        notify: Callable[..., None],
        refreshed: Callable[[], None],
        record: Callable[[int, str], None],
    ) -> None:
        self.cell = cell
        self.config = config
        self.maps = maps
        self._T_world_ws = T_world_ws
        self._may_command = may_command
        self._notify = notify
        self._refreshed = refreshed
        self._record = record
        self._choices = method_choices(maps.methods()) if maps is not None else ()
        self._worker: Any = None
        self._tabs = Tabs(_TabMaps)
        self._active: dict[str, ActiveMap | None] = {}
        self._fitting: dict[str, str] = {}
        self._map_ids: dict[str, Any] = {}
        self._lattice_cache: dict[tuple[str, int], Lattice] = {}
        self._lattice_jobs: dict[tuple[str, int], Any] = {}

    def start(self, worker: Any) -> None:
        """Read each follower's active map; fits and lattices go to `worker` from now on."""
        self._worker = worker
        if self.maps is not None:
            for follower in self.cell.followers:
                self._active[follower.name] = _quietly(lambda f=follower.name: self.maps.active(f))

    def stop(self) -> None:
        self._worker = None

    def build(self, client: Any) -> None:
        """A folder per follower in tab `client` (inside its current GUI container)."""
        gui = client.gui
        cid = client.client_id
        tab = self._tabs.of(client)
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
                    tab.methods[name] = dropdown
                tab.reports[name] = gui.add_markdown(report_markdown(self._active.get(name)))
                box = gui.add_checkbox("Warped lattice", initial_value=False)
                box.on_update(lambda e, f=name: self._lattice_toggled(cid, f, e.target.value))
                tab.lattice_boxes[name] = box

    def forget(self, cid: int) -> None:
        self._tabs.forget(cid)

    def driving_widgets(self, cid: int) -> list[Any]:
        """The widgets of tab cid an observer does not get (the method picks)."""
        tab = self._tabs.get(cid)
        return [] if tab is None else list(tab.methods.values())

    def enable(self, cid: int, enabled: bool) -> None:
        """Enable or disable tab cid's method picks."""
        tab = self._tabs.get(cid)
        for dropdown in () if tab is None else tab.methods.values():
            dropdown.disabled = not enabled

    def _method_picked(self, cid: int, follower: str, event: Any) -> None:
        if event.client_id is None or self.maps is None:
            return
        label = event.target.value
        try:
            method = method_from_label(label, self._choices)
        except KeyError:
            return
        active = self._active.get(follower)
        if active is not None and active.method == method:
            return
        if not self._may_command(cid):
            self._notify(cid, "method refused", "Take control first: another tab drives.")
            self._show_map(follower)
            return
        if follower in self._fitting:
            self._notify(cid, "method refused", f"A {self._fitting[follower]} fit is running.")
            self._show_map(follower)
            return
        self._fitting[follower] = label
        self._show_map(follower)
        self._refreshed()
        assert self._worker is not None
        self._worker.submit(self._refit, cid, follower, method)

    def _refit(self, cid: int, follower: str, method: str) -> None:
        assert self.maps is not None
        try:
            active = self.maps.refit(follower, method)
        except ReplicaError as exc:
            self._notify(cid, f"{label_of(method)} refused", str(exc))
        except Exception as exc:
            log.exception("ui: refit of %s failed", follower)
            self._notify(cid, f"{label_of(method)} failed", f"{type(exc).__name__}: {exc}")
        else:
            self._active[follower] = active
            self._map_ids[follower] = active.map_id
            self._record(cid, f"refit {follower} {method} map={active.map_id}")
        finally:
            self._fitting.pop(follower, None)
        self._show_map(follower)
        self._refreshed()

    def _show_map(self, follower: str) -> None:
        """Show the follower's active map (dropdown, report, lattice) in every tab."""
        active = self._active.get(follower)
        fitting = self._fitting.get(follower)
        text = report_markdown(active)
        if fitting is not None:
            text = f"_Fitting {fitting}…_  \n" + text
        for panel in self._tabs.all():
            dropdown = panel.methods.get(follower)
            if dropdown is not None and active is not None and fitting is None:
                label = label_of(active.method)
                if label not in dropdown.options:
                    dropdown.options = (*dropdown.options, label)
                dropdown.value = label
            report = panel.reports.get(follower)
            if report is not None:
                report.content = text
            box = panel.lattice_boxes.get(follower)
            if box is not None and box.value:
                self._lattice_toggled(panel.client.client_id, follower, True)

    def _lattice_toggled(self, cid: int, follower: str, on: bool) -> None:
        panel = self._tabs.get(cid)
        if panel is None:
            return
        old = panel.lattices.pop(follower, None)
        if old is not None:
            old.remove()
        if not on:
            return
        active = self._active.get(follower)
        if active is None:
            self._notify(cid, "no lattice", f"Follower {follower} has no map yet.", error=False)
            return
        key = (follower, id(active.map))
        lattice = self._lattice_cache.get(key)
        if lattice is None:
            job = self._lattice_jobs.get(key)
            if job is None and self._worker is not None:
                job = self._worker.submit(self._compute_lattice, active)
                self._lattice_jobs[key] = job
            if job is not None:
                job.add_done_callback(lambda _f: self._lattice_ready(cid, follower))
            return
        self._draw_lattice(panel, follower, lattice)

    def _compute_lattice(self, active: ActiveMap) -> Lattice:
        key = (active.follower, id(active.map))
        try:
            lattice = warped_lattice(
                active.map,
                self.config.workspace_lo_m,
                self.config.workspace_hi_m,
                self.config.lattice_spacing_m,
                subdivisions=self.config.lattice_subdivisions,
                gradient_cap=self.config.gradient_cap,
            )
            self._lattice_cache[key] = lattice
            return lattice
        finally:
            self._lattice_jobs.pop(key, None)

    def _lattice_ready(self, cid: int, follower: str) -> None:
        panel = self._tabs.get(cid)
        if panel is None:
            return
        box = panel.lattice_boxes.get(follower)
        active = self._active.get(follower)
        if box is None or not box.value or active is None:
            return
        lattice = self._lattice_cache.get((follower, id(active.map)))
        if lattice is None:
            self._notify(cid, "lattice failed", f"Could not draw the map of {follower}.")
            return
        self._draw_lattice(panel, follower, lattice)

    def _draw_lattice(self, panel: Any, follower: str, lattice: Lattice) -> None:
        old = panel.lattices.pop(follower, None)
        if old is not None:
            old.remove()
        T = self._T_world_ws[follower]
        points = transform_points(T, lattice.segments).astype(np.float32)
        panel.lattices[follower] = panel.client.scene.add_line_segments(
            f"/followers/{follower}/lattice",
            points=points,
            colors=lattice.colors,
            thickness=1.5,
            thickness_units="screen",
        )

    def lattice(self, follower: str) -> Lattice | None:
        """The cached lattice of the follower's active map (None until computed)."""
        active = self._active.get(follower)
        if active is None:
            return None
        return self._lattice_cache.get((follower, id(active.map)))

    def active_map(self, follower: str) -> ActiveMap | None:
        return self._active.get(follower)

    def lattice_shown(self, client_id: int, follower: str) -> bool:
        """Whether tab `client_id` currently draws the follower's warped lattice."""
        panel = self._tabs.get(client_id)
        return panel is not None and follower in panel.lattices

    def fitting(self) -> dict[str, str]:
        """follower -> label of the method being fitted, for fits in progress."""
        return dict(self._fitting)

    def watch(self, snap: Any) -> None:
        """Pick up map switches made elsewhere (REST) from the snapshot's map ids."""
        if self.maps is None or snap is None or self._worker is None:
            return
        for follower in self.cell.followers:
            robot = snap.robots.get(follower.name)
            if robot is None or follower.name in self._fitting:
                continue
            map_id = getattr(robot, "map_id", None)
            if map_id != self._map_ids.get(follower.name, object()):
                self._map_ids[follower.name] = map_id
                self._worker.submit(self._reload_map, follower.name)

    def _reload_map(self, follower: str) -> None:
        assert self.maps is not None
        active = _quietly(lambda: self.maps.active(follower))
        current = self._active.get(follower)
        if active is None and current is None:
            return
        if (
            active is not None
            and current is not None
            and active.map_id == current.map_id
            and active.map is current.map
        ):
            return
        self._active[follower] = active
        self._show_map(follower)


def _quietly(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except Exception:
        log.exception("ui: call failed")
        return None
