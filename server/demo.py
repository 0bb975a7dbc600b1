"""The demo setup loaded on first start: the paper's Experiment 1 cell (Table "Target
positions in each environment", preset values), left arm primary, right arm follower."""

from __future__ import annotations

import logging
from typing import Any

from server.errors import ServerError

log = logging.getLogger(__name__)

# keypoint -> position [m] in each arm's workspace frame (parallel to the world; the right
# arm's sits 0.6 m along y, see sim.paper_cell), as in the paper's table.
LEFT_KEYPOINTS = {
    "red": (0.79, 0.48, 1.02),
    "blue": (0.55, 0.16, 1.22),
    "green": (0.45, 0.41, 1.26),
    "yellow": (0.68, 0.24, 1.02),
}
RIGHT_KEYPOINTS = {
    "red": (0.50, 0.20, 1.20),
    "blue": (0.70, 0.20, 1.20),
    "green": (0.70, 0.40, 1.20),
    "yellow": (0.50, 0.40, 1.20),
}
DEMO_METHOD = "tadiff"
_META_KEY = "demo_loaded"


def load_demo(services: Any) -> bool:
    """Create workspaces `left`/`right`, fit a TA-DIFF map and assign it to `right_arm`, once.

    Runs only on a database that never had it (a `meta` flag), skips parts that exist and
    logs (never raises) when the fit is impossible. Returns whether it ran.
    """
    store = services.store
    with store.read() as conn:
        if conn.execute("SELECT 1 FROM meta WHERE key = ?", (_META_KEY,)).fetchone():
            return False
    ws = services.workspaces
    for name, robot, kps in (
        ("left", "left_arm", LEFT_KEYPOINTS),
        ("right", "right_arm", RIGHT_KEYPOINTS),
    ):
        if not ws.exists(name):
            keypoints = [{"name": k, "position": p, "source": "manual"} for k, p in kps.items()]
            ws.create(name, robot, "workspace", keypoints)
    try:
        existing = services.maps.list(primary="left", follower="right")
        record = existing[0] if existing else services.maps.create("left", "right", DEMO_METHOD)
        services.teleop.assign_map("right_arm", record.id)
        log.info("demo: map %s (%s) left -> right drives right_arm", record.id, record.method)
    except (ServerError, ImportError) as exc:
        log.warning("demo: workspaces loaded but the demo map is not: %s", exc)
    with store.transaction() as conn:
        conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (_META_KEY, "1"))
    return True
