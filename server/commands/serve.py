"""`replica serve`: the REST API (uvicorn), the operator UI and the control loop (a
`replica controller` child process by default, see server/runtime.py).

Prints the REST URL, the UI URL and, when it was just generated, the API token, once.
SIGINT/SIGTERM shut down gracefully: requests finish, the loop stops the arms, the store
closes.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import socket
import sys
from pathlib import Path
from typing import Any

from server.errors import SettingsError
from sim.thread_priority import raise_thread_priority

SWITCH_INTERVAL_S = 0.0005
"""Python's thread switch interval in serve (see `run`)."""
EVENT_LOOP_NICE = -10
"""The nice value of serve's event loop thread where the process may set it (see `run`)."""


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--host", help="REST bind address (default 127.0.0.1)")
    add("--port", type=int, help="REST port (default 8000; 0 picks a free one)")
    add("--ui-port", type=int, help="operator UI port (default 8080)")
    add("--data-dir", type=Path, help="database and token folder (default ./data)")
    add("--config", type=Path, help="TOML settings file")
    add("--cell", type=Path, metavar="FILE", help="cell file (TOML; default: the paper's cell)")
    add("--no-ui", action="store_true", help="do not start the operator UI")
    add("--no-loop", action="store_true", help="do not start the control loop and backend")
    add("--no-demo", action="store_true", help="do not preload the demo cell on first start")
    add("--backend", choices=["mujoco", "zenoh"], help="robot backend (default mujoco)")
    add("--zenoh-connect", action="append", metavar="EP", help="Zenoh endpoint to connect to")
    add("--zenoh-listen", action="append", metavar="EP", help="Zenoh endpoint to listen on")
    add("--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 configuration file")
    add("--tls-cert", type=Path, metavar="FILE", help="TLS certificate (PEM): serve HTTPS/WSS")
    add("--tls-key", type=Path, metavar="FILE", help="TLS private key (PEM) of --tls-cert")
    add(
        "--controller-connect",
        action="append",
        metavar="EP",
        help="drive the controllers reachable at this Zenoh endpoint (default: start a child)",
    )
    add("--log-level", choices=["debug", "info", "warning", "error"], help="log level")


def settings_from_args(args: argparse.Namespace) -> Any:
    """Settings from the flags (unset flags fall through to env, TOML, defaults)."""
    from pydantic import ValidationError

    from server.settings import load_settings

    overrides: dict[str, Any] = {
        "host": args.host,
        "port": args.port,
        "ui_port": args.ui_port,
        "data_dir": args.data_dir,
        "config": args.config,
        "cell": getattr(args, "cell", None),
        "backend": args.backend,
        "log_level": args.log_level,
        "tls_cert": getattr(args, "tls_cert", None),
        "tls_key": getattr(args, "tls_key", None),
        "ui": False if args.no_ui else None,
        "loop": False if args.no_loop else None,
        "demo": False if args.no_demo else None,
    }
    zenoh = {
        "connect": args.zenoh_connect,
        "listen": args.zenoh_listen,
        "config_file": args.zenoh_config,
    }
    zenoh = {k: v for k, v in zenoh.items() if v is not None}
    if zenoh:
        overrides["zenoh"] = zenoh
    if getattr(args, "controller_connect", None):
        overrides["controller"] = {"connect": args.controller_connect}
    try:
        return load_settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "settings"
        raise SettingsError(f"{where}: {first.get('msg')}") from None


def bind_socket(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY on accepted connections only for
    # sockets that say they are TCP; without it Nagle + delayed ACK add ~40 ms per response.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise SettingsError(f"port: cannot listen on {host}:{port}: {exc.strerror}") from None
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app
    from server.auth import resolve_token, token_path
    from server.settings import cell_of

    settings = settings_from_args(args)
    cell_of(settings)  # a bad cell file stops here, before anything starts (exit 2)
    logging.basicConfig(
        level=settings.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    token, generated = resolve_token(settings)
    app = create_app(settings)
    sock = bind_socket(settings.host, settings.port)
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    scheme = "https" if settings.tls else "http"
    config = uvicorn.Config(
        app,
        log_level=settings.log_level,
        access_log=settings.log_level == "debug",
        lifespan="on",
        timeout_graceful_shutdown=5,
        ws_ping_interval=20,
        # The UI proxy relays Viser's large scene messages; deflating them costs more CPU
        # than it saves on a LAN (Viser turns compression off for the same reason).
        ws_per_message_deflate=False,
        ssl_certfile=settings.tls_cert,
        ssl_keyfile=settings.tls_key,
    )
    server = uvicorn.Server(config)

    async def announce() -> None:
        while not server.started and not server.should_exit:
            await asyncio.sleep(0.02)
        if not server.started:
            return
        rt = app.state.services.runtime
        lines = [
            f"replica: REST {scheme}://{shown}:{port}/api/v1"
            f"  (OpenAPI {scheme}://{shown}:{port}/docs)"
        ]
        if not settings.ui:
            lines.append("replica: UI   off (--no-ui)")
        else:
            ui = f"{scheme}://{shown}:{port}/ui/" if rt.ui is not None else None
            lines.append(f"replica: UI   {ui or 'not started (see the log)'}")
        if not settings.loop:
            lines.append("replica: loop off (--no-loop)")
        elif rt.loop is None:
            lines.append("replica: loop not started (see the log)")
        if generated:
            lines.append(f"replica: API token {token}  (the admin account's)")
            lines.append(f"replica: (stored in {token_path(settings)}, mode 0600; shown only now)")
            lines.append(
                "replica: add people with `replica users add NAME --role operator`"
                " (docs/security.md)"
            )
        elif settings.api_token:
            lines.append("replica: API token from REPLICA_API_TOKEN")
        else:
            lines.append(f"replica: API token in {token_path(settings)}")
        lines.append("replica: ready (Ctrl-C to stop)")
        print("\n".join(lines), flush=True)

    async def main() -> None:
        task = asyncio.create_task(announce())
        try:
            await server.serve(sockets=[sock])
        finally:
            task.cancel()

    # The event loop shares the GIL with Zenoh's callbacks, the recorder's feeder, the UI and
    # admission checks: Python's default 5 ms switch interval lets any of them hold a target
    # PUT or an e-stop that long; the controller's loop thread uses the same 0.5 ms.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # The event loop answers the e-stop and the targets: ahead of the host's other normal
    # processes (and of frontends run beside it), below the controller's SCHED_FIFO loop.
    # Threads and children started from here inherit it; the fit workers drop it again.
    raise_thread_priority(None, EVENT_LOOP_NICE)
    try:
        # uvicorn's loop factory: uvloop when installed, like `uvicorn.run`.
        factory = getattr(config, "get_loop_factory", lambda: None)()
        if factory is None:
            asyncio.run(main())
        else:
            with asyncio.Runner(loop_factory=factory) as runner:
                runner.run(main())
    finally:
        sock.close()
    return 0 if server.started else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run(argparse.Namespace()))
