"""REST smoke checks of a running replica server, for docker/test-image.sh.

Standard library only: it runs on the host's python3, outside the image.

    python3 docker/smoke.py wait     URL SECONDS PID   # /healthz answers 200 (PID must live)
    python3 docker/smoke.py api      URL TOKEN STATE   # 401, workspace upload, TA-DIFF fit
    python3 docker/smoke.py persists URL TOKEN STATE   # what `api` wrote survived a restart
    python3 docker/smoke.py zenoh    URL TOKEN SECONDS # arms report over Zenoh, no fault

Each prints one `ok:` line per check and exits 1 with `FAIL:` and the response on the first
failure.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import urllib.error
import urllib.request
from typing import Any

TIMEOUT_S = 120.0  # a TA-DIFF fit on a loaded 2-core machine can take a while

# Two workspaces of the same four named keypoints [m], the follower's moved a little: a map
# that neither folds nor is steep. Names, not order, pair them (the follower's are shuffled).
_C, _S = math.cos(0.1), math.sin(0.1)  # half of a 0.2 rad turn about z


def _workspace(name: str, robot: str, positions: dict[str, list[float]], wxyz: list[float]) -> dict:
    keypoints = [
        {"name": k, "position": p, "wxyz": wxyz, "source": "manual"} for k, p in positions.items()
    ]
    return {"name": name, "robot": robot, "frame": "world", "keypoints": keypoints}


PRIMARY = _workspace(
    "smoke_primary",
    "left_arm",
    {
        "red": [0.45, 0.10, 0.95],
        "blue": [0.75, 0.10, 0.95],
        "green": [0.45, 0.45, 0.95],
        "yellow": [0.75, 0.45, 1.05],
    },
    [1.0, 0.0, 0.0, 0.0],
)
FOLLOWER = _workspace(
    "smoke_follower",
    "right_arm",
    {
        "yellow": [0.72, 0.40, 1.10],
        "green": [0.40, 0.50, 0.95],
        "blue": [0.78, 0.15, 0.97],
        "red": [0.50, 0.05, 0.95],
    },
    [_C, 0.0, 0.0, _S],
)


class SmokeError(Exception):
    pass


def request(method: str, url: str, token: str | None = None, body: Any = None) -> tuple[int, Any]:
    """(status, decoded JSON or text) of one request; never raises on an HTTP status."""
    headers = {"Accept": "application/json"}
    data = None
    if body is not None:
        data = json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=data, headers=headers, method=method)
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT_S) as response:
            status, raw = response.status, response.read()
    except urllib.error.HTTPError as exc:
        status, raw = exc.code, exc.read()
    try:
        return status, json.loads(raw) if raw else None
    except ValueError:
        return status, raw.decode(errors="replace")


def expect(what: str, status: int, payload: Any, want: int) -> Any:
    if status != want:
        raise SmokeError(f"{what}: HTTP {status}, expected {want}: {payload}")
    print(f"ok: {what} -> {status}", flush=True)
    return payload


def wait_healthy(base: str, timeout_s: float, pid: int) -> None:
    deadline = time.monotonic() + timeout_s
    last = "no answer yet"
    while time.monotonic() < deadline:
        if not os.path.exists(f"/proc/{pid}"):
            raise SmokeError(f"the server process {pid} exited before /healthz answered")
        try:
            status, payload = request("GET", f"{base}/healthz")
            if status == 200:
                print(f"ok: GET /healthz -> 200 {payload}", flush=True)
                return
            last = f"HTTP {status}: {payload}"
        except OSError as exc:
            last = str(exc)
        time.sleep(0.5)
    raise SmokeError(f"/healthz did not answer 200 within {timeout_s:.0f} s ({last})")


def check_api(base: str, token: str, state_path: str) -> None:
    api = f"{base}/api/v1"
    status, payload = request("GET", f"{api}/workspaces")
    expect("GET /api/v1/workspaces without a token", status, payload, 401)
    status, payload = request("GET", f"{api}/workspaces", "x" * 32)
    expect("GET /api/v1/workspaces with a wrong token", status, payload, 401)
    for ws in (PRIMARY, FOLLOWER):
        status, payload = request("POST", f"{api}/workspaces", token, ws)
        expect(f"POST /api/v1/workspaces {ws['name']}", status, payload, 201)
    status, payload = request("GET", f"{api}/workspaces/{FOLLOWER['name']}", token)
    got = expect(f"GET /api/v1/workspaces/{FOLLOWER['name']}", status, payload, 200)
    if sorted(k["name"] for k in got["keypoints"]) != ["blue", "green", "red", "yellow"]:
        raise SmokeError(f"workspace read back with other keypoints: {got}")

    fit = {"primary": PRIMARY["name"], "follower": FOLLOWER["name"], "method": "tadiff"}
    started = time.monotonic()
    status, payload = request("POST", f"{api}/maps", token, {**fit, "options": {}})
    fitted = expect("POST /api/v1/maps (TA-DIFF fit)", status, payload, 201)
    print(f"   fit took {time.monotonic() - started:.2f} s over REST", flush=True)
    report = fitted["report"]
    if fitted["method"] != "tadiff" or fitted["stale"] is not False:
        raise SmokeError(f"unexpected map: {fitted}")
    # TA-DIFF approximates its keypoints (about 5 mm on these), it does not interpolate them.
    if not report["error_max_m"] <= 0.02:
        raise SmokeError(f"TA-DIFF fit misses its keypoints by {report['error_max_m']} m")
    print(f"   keypoint error max {report['error_max_m']:.2e} m", flush=True)

    map_id = fitted["id"]
    status, payload = request("GET", f"{api}/maps/{map_id}", token)
    expect(f"GET /api/v1/maps/{map_id}", status, payload, 200)
    dst = {k["name"]: k["position"] for k in FOLLOWER["keypoints"]}
    for kp in PRIMARY["keypoints"]:
        pose = {"position": kp["position"], "wxyz": kp["wxyz"]}
        status, payload = request("POST", f"{api}/maps/{map_id}/evaluate", token, pose)
        mapped = expect(f"POST /api/v1/maps/{map_id}/evaluate {kp['name']}", status, payload, 200)
        miss_m = math.dist(mapped["position"], dst[kp["name"]])
        if not miss_m <= report["error_max_m"] + 1e-6:
            raise SmokeError(f"{kp['name']} maps {miss_m:.4f} m away from its partner")
    with open(state_path, "w", encoding="utf-8") as f:
        json.dump({"map_id": map_id}, f)


def check_persists(base: str, token: str, state_path: str) -> None:
    with open(state_path, encoding="utf-8") as f:
        map_id = json.load(f)["map_id"]
    api = f"{base}/api/v1"
    for ws in (PRIMARY, FOLLOWER):
        status, payload = request("GET", f"{api}/workspaces/{ws['name']}", token)
        expect(f"GET /api/v1/workspaces/{ws['name']} after restart", status, payload, 200)
    status, payload = request("GET", f"{api}/maps/{map_id}", token)
    expect(f"GET /api/v1/maps/{map_id} after restart", status, payload, 200)


def check_zenoh(base: str, token: str, timeout_s: float) -> None:
    """Both arms report joint states through the Zenoh router and the loop runs fault-free."""
    api = f"{base}/api/v1"
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        status, state = request("GET", f"{api}/teleop/state", token)
        last = state
        if status == 200 and state["loop"] is not None:
            robots = state["robots"]
            flowing = all(r["joint_positions"] is not None for r in robots.values())
            faults = [r["fault"] for r in robots.values() if r["fault"]]
            if state["fault"] is None and flowing and not faults and len(robots) >= 2:
                print(f"ok: teleop state over Zenoh: {sorted(robots)} report joints, no fault")
                status, ready = request("GET", f"{base}/readyz")
                expect("GET /readyz (loop running on the Zenoh backend)", status, ready, 200)
                return
            if state["fault"] is not None and flowing and not faults:
                # A fault latched before the first states arrived; states flow now.
                request("POST", f"{api}/teleop/reset", token)
        time.sleep(1.0)
    raise SmokeError(f"no fault-free state over Zenoh within {timeout_s:.0f} s: {last}")


def main(argv: list[str]) -> int:
    try:
        match argv:
            case ["wait", base, timeout_s, pid]:
                wait_healthy(base, float(timeout_s), int(pid))
            case ["api", base, token, state]:
                check_api(base, token, state)
            case ["persists", base, token, state]:
                check_persists(base, token, state)
            case ["zenoh", base, token, timeout_s]:
                check_zenoh(base, token, float(timeout_s))
            case _:
                print(__doc__, file=sys.stderr)
                return 2
    except (SmokeError, OSError, KeyError, TypeError, ValueError) as exc:
        print(f"FAIL: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
