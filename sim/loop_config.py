"""`LoopConfig`: the control loop's and safety layer's settings.

`server.settings.LoopSettings` exposes the first fields as settings, taking their types and
defaults from here (the server builds this with `LoopConfig(**settings.control.model_dump())`);
the rest are tuning with safe defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M
from sim.errors import SimError


@dataclass(frozen=True)
class LoopConfig:
    """Control loop and safety settings (SI units)."""

    rate_hz: float = 500.0
    kp: float = 2.0
    feedforward: bool = True
    max_speed_mps: float = 0.25
    max_joint_speed_rps: float = 1.0
    watchdog_timeout_s: float = 0.2
    blend_s: float = 1.0
    max_gradient: float = 50.0
    workspace_lo_m: tuple[float, float, float] = DEFAULT_BOX_LO_M
    workspace_hi_m: tuple[float, float, float] = DEFAULT_BOX_HI_M
    # --- beyond LoopSettings ---
    stop_decel_s: float = 0.25
    """Watchdog / disengage: time to ramp the last command down to zero [s]."""
    engage_blend_s: float = 1.0
    """Engage: time over which each arm's target moves from where the arm is to its live
    target [s] (0: at once, the speed limiter still applies)."""
    reach_m: float = 0.85
    """Largest distance from the shoulder to the flange of a target pose (UR5e: 0.85 m)."""
    ik_damping: float = 0.05
    """Weight of |theta_dot|^2 in the QP relative to the task (the paper's 1.0 is very soft)."""
    orientation_cost: float = 0.5
    """Weight of the orientation error relative to the position error [m/rad]."""
    hard_joint_speed_factor: float = 2.0
    """The QP's own joint velocity bound, as a multiple of max_joint_speed_rps (the smooth
    limiter keeps commands below max_joint_speed_rps; the QP bound is a backstop)."""
    limiter_release_s: float = 0.2
    """Time a limited command scale takes to ramp back from 0 to 1 [s]."""
    feedforward_filter_s: float = 0.02
    """Low-pass time constant of the primary target's velocity estimate [s]."""
    quality_spacing_m: float = 0.02
    """Grid spacing of the admission check of a map over the workspace box [m]."""
    stats_window: int = 2000
    """Ticks over which rate and tick time percentiles are measured."""
    switch_interval_s: float | None = 0.0005
    """Python's thread switch interval while the loop's thread runs (`sys.setswitchinterval`;
    the default 5 ms would let any busy thread delay a 2 ms tick); None leaves it alone."""
    thread_nice: int | None = -10
    """Nice value asked for the loop's own OS thread, so browsers or fits on the same machine
    do not starve it (needs root or CAP_SYS_NICE; otherwise the thread keeps the process's
    and the snapshot says `priority_raised: False`); None leaves it alone."""

    wake_min_spacing: float | None = 0.5
    """A new target or command wakes the loop's thread for a tick at once (instead of at the
    next slot of the fixed schedule, up to one period later), once this fraction of a period
    has passed since the last tick started; the schedule then runs on from that tick. Bounds
    the tick rate at 1 / (wake_min_spacing * period) whatever the input rate. None: the fixed
    schedule only."""

    sched_fifo_priority: int | None = None
    """SCHED_FIFO priority (1..99) asked for the loop's own OS thread (needs root or
    CAP_SYS_NICE; otherwise it keeps its class and `ControlLoop.sched_fifo` is False); None
    leaves the scheduling class alone. `replica controller` asks for it by default."""

    def __post_init__(self) -> None:
        positive = (
            "rate_hz",
            "kp",
            "max_speed_mps",
            "max_joint_speed_rps",
            "watchdog_timeout_s",
            "max_gradient",
            "stop_decel_s",
            "reach_m",
            "orientation_cost",
            "hard_joint_speed_factor",
            "limiter_release_s",
            "quality_spacing_m",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise SimError(f"loop config: {name} must be a positive number, got {value!r}")
        for name in ("blend_s", "engage_blend_s", "ik_damping", "feedforward_filter_s"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise SimError(f"loop config: {name} must be a number >= 0, got {value!r}")
        if self.rate_hz > 2000:
            raise SimError(f"loop config: rate_hz must be <= 2000, got {self.rate_hz}")
        if self.kp / self.rate_hz > 1:
            raise SimError("loop config: kp / rate_hz must be <= 1 (the P step overshoots)")
        if self.hard_joint_speed_factor < 1:
            raise SimError("loop config: hard_joint_speed_factor must be >= 1")
        si = self.switch_interval_s
        if si is not None and (not isinstance(si, int | float) or not 0 < si <= 0.1):
            raise SimError(
                f"loop config: switch_interval_s must be in (0, 0.1] s or None, got {si!r}"
            )
        nice = self.thread_nice
        if nice is not None and (
            isinstance(nice, bool) or not isinstance(nice, int) or not -20 <= nice <= 19
        ):
            raise SimError(
                f"loop config: thread_nice must be an integer in [-20, 19], got {nice!r}"
            )
        fifo = self.sched_fifo_priority
        if fifo is not None and (
            isinstance(fifo, bool) or not isinstance(fifo, int) or not 1 <= fifo <= 99
        ):
            raise SimError(
                f"loop config: sched_fifo_priority must be an integer in [1, 99], got {fifo!r}"
            )
        wake = self.wake_min_spacing
        if wake is not None and (
            isinstance(wake, bool) or not isinstance(wake, int | float) or not 0.1 <= wake <= 1
        ):
            raise SimError(
                f"loop config: wake_min_spacing must be in [0.1, 1] (of a period) or None, "
                f"got {wake!r}"
            )
        if int(self.stats_window) < 10:
            raise SimError("loop config: stats_window must be >= 10 ticks")
        for name in ("workspace_lo_m", "workspace_hi_m"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise SimError(f"loop config: {name} must be 3 finite numbers [m]")
            object.__setattr__(self, name, value)
        if any(lo >= hi for lo, hi in zip(self.workspace_lo_m, self.workspace_hi_m, strict=True)):
            raise SimError(
                "loop config: workspace_lo_m must be below workspace_hi_m on every axis, got "
                f"{self.workspace_lo_m} and {self.workspace_hi_m}"
            )
        object.__setattr__(self, "feedforward", bool(self.feedforward))
        object.__setattr__(self, "stats_window", int(self.stats_window))

    @property
    def dt_s(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
