"""The UI's own configuration (`server` builds it from Settings; `web` never sees Settings)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M
from web.errors import UIConfigError


@dataclass(frozen=True)
class UIConfig:
    """How the operator UI serves and draws.

    host, port: where Viser listens (port 0 picks a free one).
    pose_rate_hz: how often arm meshes, targets and gizmos are re-posed from the latest
        snapshot; the control loop runs far faster, the browser needs no more than ~30 Hz.
    status_rate_hz: how often the status panel and widget states are refreshed.
    workspace_lo_m, workspace_hi_m: the primary workspace box [m] (workspace frame) whose
        regular grid the warped lattice draws.
    lattice_spacing_m: grid spacing of the warped lattice [m].
    lattice_subdivisions: pieces each lattice edge is cut into so its image can bend.
    gradient_cap: local gradient drawn fully red (the loop's admission limit is a good choice).
    mesh_max_faces: triangles kept per distinct mesh (vertex clustering), so a headless
        browser receives the cell in seconds.
    nudge_step_m: step of the primary target's nudge buttons [m].
    gil_switch_interval_s: when set, `sys.setswitchinterval` while the UI runs (restored on
        stop): a shorter interval hands the GIL back to the control loop's thread sooner
        when the UI's threads are busy (Python's default is 5 ms, longer than a 500 Hz tick).
    heartbeat: while engaged, re-send the target the controlling tab set at `pose_rate_hz`,
        from a thread of its own at a raised priority (not behind the scene's posing)
        (the loop's watchdog stops the arms when the target goes quiet longer than its
        timeout; the heartbeat stops when the tab leaves or another source moves the target).
    """

    host: str = "127.0.0.1"
    port: int = 8080
    pose_rate_hz: float = 30.0
    status_rate_hz: float = 5.0
    workspace_lo_m: tuple[float, float, float] = DEFAULT_BOX_LO_M
    workspace_hi_m: tuple[float, float, float] = DEFAULT_BOX_HI_M
    lattice_spacing_m: float = 0.1
    lattice_subdivisions: int = 4
    gradient_cap: float = 50.0
    mesh_max_faces: int = 1500
    nudge_step_m: float = 0.01
    heartbeat: bool = True
    gil_switch_interval_s: float | None = None
    title: str = "replica operator"

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise UIConfigError(f"port: {self.port} is not in 0..65535")
        for name in ("pose_rate_hz", "status_rate_hz", "lattice_spacing_m", "nudge_step_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise UIConfigError(f"{name}: must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.gradient_cap) and self.gradient_cap > 1):
            raise UIConfigError(f"gradient_cap: must be > 1, got {self.gradient_cap!r}")
        gil = self.gil_switch_interval_s
        if gil is not None and not (math.isfinite(gil) and 0 < gil <= 0.1):
            raise UIConfigError(f"gil_switch_interval_s: must be in (0, 0.1] s, got {gil!r}")
        if self.lattice_subdivisions < 1:
            raise UIConfigError(
                f"lattice_subdivisions: must be >= 1, got {self.lattice_subdivisions}"
            )
        if self.mesh_max_faces < 12:
            raise UIConfigError(f"mesh_max_faces: must be >= 12, got {self.mesh_max_faces}")
        lo, hi = self.workspace_lo_m, self.workspace_hi_m
        if len(lo) != 3 or len(hi) != 3:
            raise UIConfigError("workspace_lo_m, workspace_hi_m: need three values each")
        if not all(
            math.isfinite(a) and math.isfinite(b) and a < b for a, b in zip(lo, hi, strict=False)
        ):
            raise UIConfigError(
                f"workspace_lo_m/workspace_hi_m: need finite lo < hi per axis, got {lo} / {hi}"
            )
