"""The operator UI's follower maps: each follower panel's method pick (refits off the posing
thread), its report, and its warped lattice (computed once per map, drawn per tab); map
switches made elsewhere (REST) picked up from the loop's snapshots.

A part of `web.ui.OperatorUI` (which it is mixed into): it uses the UI's state (`_active`,
`_fitting`, `_map_ids`, `_lattice_cache`, `_lattice_jobs`, `_panels`, `_worker`) and its
helpers (`_notify`, `_refresh_now`, `_call_quietly`), and nothing else.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from mapping.errors import ReplicaError
from web.lattice import Lattice, warped_lattice
from web.ports import ActiveMap
from web.posing import transform_points
from web.status import report_markdown
from web.widgets import label_of, method_from_label

log = logging.getLogger("web.ui")


class FollowerMaps:
    """Method pick, report and lattice of every follower (mixed into `OperatorUI`)."""

    # Provided by OperatorUI.
    _active: dict[str, ActiveMap | None]
    _fitting: dict[str, str]
    _map_ids: dict[str, Any]
    _lattice_cache: dict[tuple[str, int], Lattice]
    _lattice_jobs: dict[tuple[str, int], Any]
    _panels: dict[int, Any]
    _T_world_ws: dict[str, np.ndarray]
    _worker: Any
    _lock: Any
    _choices: Any
    maps: Any
    control: Any
    config: Any
    cell: Any

    def _notify(self, cid: int, title: str, body: str, *, error: bool = True) -> None:
        raise NotImplementedError

    def _refresh_now(self) -> None:
        raise NotImplementedError

    def _call_quietly(self, fn: Any) -> Any:
        raise NotImplementedError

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
        if not self.control.may_command(cid):
            self._notify(cid, "method refused", "Take control first: another tab drives.")
            self._show_map(follower)
            return
        if follower in self._fitting:
            self._notify(cid, "method refused", f"A {self._fitting[follower]} fit is running.")
            self._show_map(follower)
            return
        self._fitting[follower] = label
        self._show_map(follower)
        self._refresh_now()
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
            self.access.record(cid, f"refit {follower} {method} map={active.map_id}")
        finally:
            self._fitting.pop(follower, None)
        self._show_map(follower)
        self._refresh_now()

    def _show_map(self, follower: str) -> None:
        """Show the follower's active map (dropdown, report, lattice) in every tab."""
        active = self._active.get(follower)
        fitting = self._fitting.get(follower)
        text = report_markdown(active)
        if fitting is not None:
            text = f"_Fitting {fitting}…_  \n" + text
        with self._lock:
            panels = list(self._panels.values())
        for panel in panels:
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
        panel = self._panels.get(cid)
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
        panel = self._panels.get(cid)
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
        panel = self._panels.get(client_id)
        return panel is not None and follower in panel.lattices

    def fitting(self) -> dict[str, str]:
        """follower -> label of the method being fitted, for fits in progress."""
        return dict(self._fitting)

    def _watch_maps(self, snap: Any) -> None:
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
        active = self._call_quietly(lambda: self.maps.active(follower))  # type: ignore[union-attr]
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
