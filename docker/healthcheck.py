#!/opt/replica/bin/python
"""The image's HEALTHCHECK: exit 0 when `GET /healthz` answers 200, else 1 (standard library
only, since slim images have no curl).

The URL comes from `/tmp/replica-healthz-url`, written by the entrypoint from the effective
settings; without it, from `REPLICA_HOST` / `REPLICA_PORT`.
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.error
import urllib.request

# Overridable so tests on a host do not share one file; never needed in a container.
HEALTH_URL_FILE = os.environ.get("REPLICA_HEALTHZ_URL_FILE", "/tmp/replica-healthz-url")
TIMEOUT_S = 4.0  # below the HEALTHCHECK --timeout of 5 s, so the reason gets printed


def health_url() -> str:
    try:
        with open(HEALTH_URL_FILE, encoding="utf-8") as f:
            url = f.read().strip()
        if url:
            return url
    except OSError:
        pass
    host = os.environ.get("REPLICA_HOST", "127.0.0.1").strip().strip("[]")
    if host in ("", "0.0.0.0"):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    if ":" in host:
        host = f"[{host}]"
    scheme = "https" if os.environ.get("REPLICA_TLS_CERT") else "http"
    return f"{scheme}://{host}:{os.environ.get('REPLICA_PORT', '8000')}/healthz"


def main() -> int:
    url = health_url()
    try:
        # Under TLS the probe only asks whether the process answers on its own loopback:
        # the certificate names the public host, not 127.0.0.1, so it is not verified here.
        context = ssl._create_unverified_context() if url.startswith("https:") else None
        with urllib.request.urlopen(url, timeout=TIMEOUT_S, context=context) as response:
            status = response.status
    except urllib.error.HTTPError as exc:
        status = exc.code
    except (OSError, ValueError) as exc:
        print(f"unhealthy: {url}: {exc}", file=sys.stderr)
        return 1
    if status != 200:
        print(f"unhealthy: {url}: HTTP {status}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
