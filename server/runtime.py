"""Start and stop what the settings ask for besides the API: the controllers and the UI.

By default the control loop runs in child processes (`replica controller`, one per
`controller.split` entry, on a loopback Zenoh link) that die with this one and are restarted
when they die; `controller.connect` drives controllers that run elsewhere instead, and
`controller.in_process` keeps the loop in this process (no Zenoh). The teleop service drives
all of them through one `sim.controller.ControllerClient` (or the in-process `ControlLoop`).

Everything heavy (MuJoCo, mink, viser, Zenoh) is imported here, lazily and only when asked,
so `replica serve --no-loop --no-ui` imports none of it.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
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
    children: list[Any] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ui_url(self) -> str | None:
        return getattr(self.ui, "url", None)


def cell_for(settings: Settings) -> Any:
    """The cell replica drives: the one place it comes from (the settings' cell file or
    `[cell]` table, else the paper's; `replica serve` checked it in MuJoCo before starting)."""
    from server.settings import cell_of

    return cell_of(settings, check=False)


def cell_argv(settings: Settings, run_dir: Path) -> list[str]:
    """`--cell FILE` for a controller child: the settings' cell file as it is, a `[cell]`
    table written as JSON beside the run's other files, nothing for the paper's cell."""
    if settings.cell is None:
        return []
    if isinstance(settings.cell, dict):
        path = run_dir / f"cell-{os.getpid()}.json"
        path.write_text(json.dumps(settings.cell))
        return ["--cell", str(path)]
    return ["--cell", str(Path(settings.cell).resolve())]


def cell_from_file(path: Path) -> Any:
    """The cell of a cell file: TOML (docs/cell.md), or a `[cell]` table as JSON (what
    `cell_argv` writes); raises the cell file's error naming the problem."""
    from server.errors import SettingsError
    from sim.cell_file import cell_from_table, check_cell, load_cell

    if Path(path).suffix != ".json":
        return load_cell(path)
    try:
        table = json.loads(Path(path).read_text())
    except OSError as exc:
        raise SettingsError(f"cell: cannot read '{path}': {exc.strerror}") from None
    except ValueError as exc:
        raise SettingsError(f"cell: '{path}' is not JSON: {exc}") from None
    cell = cell_from_table(table, str(path))
    check_cell(cell, str(path))
    return cell


def loop_config(settings: Settings, **extra: Any) -> Any:
    """`sim.LoopConfig` from `settings.control` (fields of the same names) and `extra`."""
    import dataclasses

    from sim import LoopConfig

    given = {**settings.control.model_dump(), **extra}
    names = {f.name for f in dataclasses.fields(LoopConfig)}
    return LoopConfig(**{k: v for k, v in given.items() if k in names})


def start_loop(settings: Settings, services: Any, runtime: Runtime) -> None:
    """The control loop: controller children (default), remote controllers, or in-process."""
    if not settings.controller.in_process:
        start_controllers(settings, services, runtime)
        return
    try:
        import sim
        from server.backends import build_backend
    except ImportError as exc:
        msg = f"control loop not started: {exc} (the twin/backend is not available)"
        log.error(msg)
        runtime.problems.append(msg)
        return
    runtime.cell = cell_for(settings)
    runtime.backend = build_backend(settings, runtime.cell)
    try:
        fifo = settings.controller.sched_fifo_priority
        config = loop_config(settings, sched_fifo_priority=fifo)
        runtime.loop = sim.ControlLoop(runtime.cell, runtime.backend, config)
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


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_config(settings: Settings, zenoh: Any) -> Any:
    from sim.controller.client import ClientConfig

    c, ctl = settings.controller, settings.control
    return ClientConfig(
        cell_key=c.cell_key,
        zenoh=zenoh,
        heartbeat_period_s=c.heartbeat_period_s,
        lost_timeout_s=c.lost_timeout_s,
        command_timeout_s=c.command_timeout_s,
        workspace_lo_m=tuple(ctl.workspace_lo_m),
        workspace_hi_m=tuple(ctl.workspace_hi_m),
    )


def child_argv(settings: Settings, cell: list[str], arms: str, cid: str, link: str) -> list[str]:
    """`replica controller` for one child: the cell by file (`cell_argv`), the link by
    endpoint; every other setting goes through the environment (`child_env`)."""
    argv = [sys.executable, "-m", "server.cli", "controller", *cell]
    argv += ["--id", cid, "--connect", link, "--parent-pid", str(os.getpid())]
    if arms:
        argv += ["--arms", arms]
    return argv


def child_env(settings: Settings) -> dict[str, str]:
    """This server's effective settings for a child, as `REPLICA_*` variables."""
    env = dict(os.environ)
    env.pop("REPLICA_CONFIG", None)  # everything it said is in the variables below
    for key in list(env):
        if key.startswith(("REPLICA_CONTROL", "REPLICA_ZENOH")):
            del env[key]  # nested ones (REPLICA_CONTROLLER__LISTEN) would override the JSON
    env["REPLICA_BACKEND"] = settings.backend
    env["REPLICA_LOG_LEVEL"] = settings.log_level
    for name in ("control", "zenoh"):
        env[f"REPLICA_{name.upper()}"] = getattr(settings, name).model_dump_json()
    # The child's link endpoints are its flags; serve's own would collide with them.
    link_free = settings.controller.model_copy(update={"listen": [], "connect": []})
    env["REPLICA_CONTROLLER"] = link_free.model_dump_json()
    env["REPLICA_DATA_DIR"] = str(settings.data_dir)
    return env


class ControllerChild:
    """One `replica controller` child, restarted when it dies (while the server runs)."""

    def __init__(self, argv: list[str], env: dict[str, str], name: str) -> None:
        self.argv, self.env, self.name = argv, env, name
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self._stop = threading.Event()
        self._started = threading.Event()
        # Spawned from this long-lived thread: PR_SET_PDEATHSIG fires when the thread that
        # forked the child ends, so a short-lived one would kill the child early.
        self._thread = threading.Thread(target=self._supervise, name=f"replica-{name}", daemon=True)

    def start(self) -> ControllerChild:
        self._thread.start()
        self._started.wait(10)
        return self

    def _supervise(self) -> None:
        from server.lifeline import on_parent_death

        while not self._stop.is_set():
            self.proc = subprocess.Popen(
                self.argv, env=self.env, stdin=subprocess.DEVNULL, preexec_fn=on_parent_death()
            )
            self._started.set()
            code = self.proc.wait()
            if self._stop.is_set():
                return
            log.error("controller %s exited with %s; restarting it", self.name, code)
            self.restarts += 1
            self._stop.wait(0.5)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout_s)
        self._thread.join(timeout_s)


def start_controllers(settings: Settings, services: Any, runtime: Runtime) -> None:
    from server.backends import zenoh_link_config
    from sim.controller.client import ControllerClient

    c = settings.controller
    runtime.cell = cell = cell_for(settings)
    if c.connect:
        link = zenoh_link_config(connect=c.connect, listen=c.listen)
    else:
        listen = list(c.listen) or [f"tcp/127.0.0.1:{free_port()}"]
        # A router: anything else that connects here (a recorder, a second UI, a test) sees
        # the children's keys too.
        link = zenoh_link_config(connect=[], listen=listen, mode="router")
    client = ControllerClient(cell, client_config(settings, link)).start()
    runtime.loop = client
    roles = {arm.name: arm.role for arm in cell.arms}
    services.teleop.attach_loop(client, roles, push_maps=False)  # once they are up
    client.on_controller_up(lambda cid: services.teleop.push_maps_soon())
    if not c.connect:
        run_dir = Path(settings.data_dir) / "run"
        run_dir.mkdir(parents=True, exist_ok=True)
        cell_args = cell_argv(settings, run_dir)
        groups = list(c.split) or [""]
        env = child_env(settings)
        for i, arms in enumerate(groups):
            cid = f"c{i}"
            argv = child_argv(settings, cell_args, arms, cid, link.listen[0])
            runtime.children.append(ControllerChild(argv, env, f"controller-{cid}").start())
    if not client.wait_for_arms(c.start_timeout_s):
        msg = (
            f"controllers: not every arm is driven after {c.start_timeout_s} s "
            f"({client.snapshot().fault})"
        )
        log.error(msg)
        runtime.problems.append(msg)
    else:
        services.teleop.push_maps()
        log.info("controllers running: %s", ", ".join(client.controllers()))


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
    for child in runtime.children:
        _quietly(f"{child.name}.stop", child.stop)
    runtime.children.clear()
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
