"""The demo setup loaded on first start, from the cell: one workspace per arm seeded with the
arm's keypoints (for the paper's cell, the paper's Experiment 1 table, preset values), and for
each follower whose workspace and the primary's both have keypoints, a map from the primary's
workspace to its own, assigned to it."""

from __future__ import annotations

import logging
from typing import Any

from server.errors import ServerError

log = logging.getLogger(__name__)

DEMO_METHOD = "tadiff"
_META_KEY = "demo_loaded"


def workspace_name(arm: str) -> str:
    """The demo's workspace of an arm: its name without an `_arm` suffix (`left_arm` ->
    `left`)."""
    return arm.removesuffix("_arm") or arm


def load_demo(services: Any) -> bool:
    """Create one workspace per arm of the cell and a TA-DIFF map per follower, once.

    Runs only on a database that never had it (a `meta` flag), skips parts that exist and
    logs (never raises) when a fit is impossible. Returns whether it ran.
    """
    store = services.store
    with store.read() as conn:
        if conn.execute("SELECT 1 FROM meta WHERE key = ?", (_META_KEY,)).fetchone():
            return False
    cell = services.runtime.cell
    ws = services.workspaces
    for arm in cell.arms:
        name = workspace_name(arm.name)
        if not ws.exists(name):
            keypoints = [
                {"name": k, "position": [float(v) for v in p], "source": "manual"}
                for k, p in arm.keypoints.items()
            ]
            ws.create(name, arm.name, "workspace", keypoints)
    primary = cell.primary
    for arm in cell.followers:
        if not primary.keypoints or not arm.keypoints:
            continue
        src, dst = workspace_name(primary.name), workspace_name(arm.name)
        try:
            existing = services.maps.list(primary=src, follower=dst)
            record = existing[0] if existing else services.maps.create(src, dst, DEMO_METHOD)
            services.teleop.assign_map(arm.name, record.id)
            log.info(
                "demo: map %s (%s) %s -> %s drives %s", record.id, record.method, src, dst, arm.name
            )
        except (ServerError, ImportError) as exc:
            log.warning("demo: workspace %s loaded but its map is not: %s", dst, exc)
    with store.transaction() as conn:
        conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (_META_KEY, "1"))
    return True
