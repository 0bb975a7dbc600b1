"""Start and stop what the settings ask for besides the API: the control loop and the UI.

Everything heavy (MuJoCo, mink, viser, Zenoh) is imported here, lazily and only when asked,
so `replica serve --no-loop --no-ui` imports none of it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from server.settings import Settings

log = logging.getLogger(__name__)


@dataclass
class Runtime:
    """Handles of what runs beside the API (None when not started)."""

    cell: Any = None
    backend: Any = None
    loop: Any = None
    ui: Any = None
    problems: list[str] = field(default_factory=list)

    @property
    def ui_url(self) -> str | None:
        return getattr(self.ui, "url", None)


def loop_config(settings: Settings) -> Any:
    """`sim.LoopConfig` from `settings.control` (fields of the same names)."""
    import dataclasses

    from sim import LoopConfig

    given = settings.control.model_dump()
    names = {f.name for f in dataclasses.fields(LoopConfig)}
    return LoopConfig(**{k: v for k, v in given.items() if k in names})


def start_loop(settings: Settings, services: Any, runtime: Runtime) -> None:
    try:
        import sim
        from server.backends import build_backend
    except ImportError as exc:
        msg = f"control loop not started: {exc} (the twin/backend is not available)"
        log.error(msg)
        runtime.problems.append(msg)
        return
    from server.settings import cell_of

    runtime.cell = cell_of(settings)
    runtime.backend = build_backend(settings, runtime.cell)
    try:
        runtime.loop = sim.ControlLoop(runtime.cell, runtime.backend, loop_config(settings))
        runtime.loop.start()
    except BaseException:
        runtime.backend.close()
        runtime.backend = None
        runtime.loop = None
        raise
    roles = {arm.name: arm.role for arm in runtime.cell.arms}
    services.teleop.attach_loop(runtime.loop, roles)
    log.info(
        "control loop running at %.0f Hz (%s backend)", settings.control.rate_hz, settings.backend
    )


def start_ui(settings: Settings, services: Any, runtime: Runtime) -> None:
    try:
        from server.ui_wiring import start_ui as start
    except ImportError as exc:
        msg = f"operator UI not started: {exc} (server.ui_wiring is not available)"
        log.error(msg)
        runtime.problems.append(msg)
        return
    runtime.ui = start(settings, services)


def stop(runtime: Runtime, services: Any) -> None:
    """Stop in reverse order; every step runs even if an earlier one fails."""
    if runtime.ui is not None:
        _quietly("ui.stop", runtime.ui.stop)
        runtime.ui = None
    if runtime.loop is not None:
        services.teleop.detach_loop()
        _quietly("loop.stop", runtime.loop.stop)
        runtime.loop = None
    if runtime.backend is not None:
        _quietly("backend.close", runtime.backend.close)
        runtime.backend = None


def _quietly(what: str, fn: Any) -> None:
    try:
        fn()
    except Exception:
        log.exception("%s failed during shutdown", what)
