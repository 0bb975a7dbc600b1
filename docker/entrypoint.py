#!/opt/replica/bin/python
"""Container entrypoint: run the command, but `replica serve` off loopback only with a token.

Inside a container replica listens on 0.0.0.0 (`REPLICA_HOST`) so that published ports reach
it. An API open on every interface without a token would let anyone on the network drive the
robots, so the entrypoint refuses to start rather than let the server invent a token nobody
has seen.

- `docker run IMAGE` runs `replica serve`; `docker run IMAGE --port 9000` runs
  `replica serve --port 9000`; any other command runs as given (`replica bench mapping`, `sh`).
- `REPLICA_API_TOKEN_FILE` (a Docker secret, say) is read into `REPLICA_API_TOKEN`.
- The address the server will answer on is written to `/tmp/replica-healthz-url` for the
  image's HEALTHCHECK, so `--port` given as a flag is probed correctly too.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import sys
from collections.abc import Sequence

EX_CONFIG = 78  # sysexits.h: configuration error
# Overridable so tests on a host do not share one file; never needed in a container.
HEALTH_URL_FILE = os.environ.get("REPLICA_HEALTHZ_URL_FILE", "/tmp/replica-healthz-url")
TOKEN_MIN_CHARS = 16  # the same floor as server.settings.Settings.api_token


def command_line(argv: Sequence[str]) -> list[str]:
    """The command to exec for the container's arguments `argv` (without the program name)."""
    args = list(argv)
    if not args or args[0].startswith("-"):
        return ["replica", "serve", *args]
    if args[0] == "serve":
        return ["replica", *args]
    return args


def is_loopback(host: str) -> bool:
    """True when `host` only accepts connections from inside the container."""
    host = host.strip().strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name or interface address: reachable from outside


def probe_url(host: str, port: int) -> str:
    """The `/healthz` URL that reaches a server bound to `host:port` from inside."""
    host = host.strip().strip("[]")
    if host in ("", "0.0.0.0"):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    if ":" in host:
        host = f"[{host}]"
    scheme = "https" if os.environ.get("REPLICA_TLS_CERT") else "http"
    return f"{scheme}://{host}:{port}/healthz"


def _serve_flags(args: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--host")
    parser.add_argument("--port")
    parser.add_argument("--config")
    flags, _ = parser.parse_known_args(list(args))
    return flags


def check_serve(args: Sequence[str]) -> tuple[str | None, str | None]:
    """(problem, health URL) for `replica serve args`; problem None means start it.

    Reads the settings exactly as the server will (flags, `REPLICA_` environment, TOML file).
    """
    from pydantic import ValidationError

    from mapping.errors import ReplicaError
    from server.settings import load_settings

    flags = _serve_flags(args)
    port: int | str | None = flags.port
    if port is not None:
        try:
            port = int(port)
        except ValueError:
            return f"--port: '{port}' is not a port number", None
    try:
        settings = load_settings(host=flags.host, port=port, config=flags.config)
    except (ValidationError, ReplicaError) as exc:
        return f"invalid settings: {exc}", None
    url = probe_url(settings.host, settings.port) if settings.port else None
    if is_loopback(settings.host) or settings.api_token is not None:
        return None, url
    problem = (
        f"refusing to start: replica would listen on {settings.host} (REPLICA_HOST or --host) "
        "without an API token, so anyone who can reach the container could drive the robots.\n"
        f"  Set REPLICA_API_TOKEN to a secret of at least {TOKEN_MIN_CHARS} characters "
        "(or REPLICA_API_TOKEN_FILE to a file holding it), for example\n"
        '    docker run -e REPLICA_API_TOKEN="$(openssl rand -hex 24)" ...\n'
        "  or keep the API inside the container with REPLICA_HOST=127.0.0.1."
    )
    return problem, url


def _load_token_file() -> str | None:
    path = os.environ.pop("REPLICA_API_TOKEN_FILE", None)
    if not path:
        return None
    try:
        with open(path, encoding="utf-8") as f:
            token = f.read().strip()
    except OSError as exc:
        return f"REPLICA_API_TOKEN_FILE: cannot read '{path}': {exc.strerror}"
    if not token:
        return f"REPLICA_API_TOKEN_FILE: '{path}' is empty"
    os.environ["REPLICA_API_TOKEN"] = token
    return None


def main(argv: Sequence[str]) -> int:
    problem = _load_token_file()
    args = command_line(argv)
    if problem is None and args[:2] == ["replica", "serve"]:
        problem, url = check_serve(args[2:])
        if url is not None:
            try:
                with open(HEALTH_URL_FILE, "w", encoding="utf-8") as f:
                    f.write(url + "\n")
            except OSError:
                pass  # read-only /tmp: the health check falls back to REPLICA_HOST/PORT
    if problem is not None:
        print(f"replica-entrypoint: {problem}", file=sys.stderr)
        return EX_CONFIG
    try:
        os.execvp(args[0], args)
    except OSError as exc:
        print(f"replica-entrypoint: cannot run '{args[0]}': {exc.strerror}", file=sys.stderr)
        return 127
    return 0  # not reached: exec replaced this process


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
