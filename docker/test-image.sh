#!/usr/bin/env bash
# Builds docker/Dockerfile and smoke-tests the image on a machine without a Docker engine.
#
#   sudo bash docker/test-image.sh [--fresh] [--rm-image] [--timeout SECONDS]
#   sudo bash docker/test-image.sh --clean      # remove the cached base and test image, exit
#
# As root, with buildah, podman and debootstrap (installed with apt-get when missing):
#  1. a Debian bookworm base with python3 + venv (debootstrap --variant=minbase, imported with
#     podman), cached as localhost/replica-test-base:bookworm for 7 days;
#  2. `buildah bud --isolation chroot --layers` of the real Dockerfile with --build-arg BASE=
#     that base (the machine's CA bundle is mounted into the RUN steps so pip can download);
#  3. checks the image's config (user, ports, volume, health check, entrypoint, command);
#  4. the entrypoint refuses 0.0.0.0 without a token; the user inside is not root;
#  5. `replica serve` inside (buildah run shares the host's network) on free loopback
#     ports: /healthz, the image's own HEALTHCHECK command, 401 without the token, a
#     workspace upload and a TA-DIFF fit over REST with it;
#  6. a new container on the same /data (an upgrade) still has the workspaces and the map;
#  7. compose's wiring: a Zenoh router (a router-mode session: zenohd's image cannot run here),
#     `replica robot-sim` and `replica serve` with REPLICA_BACKEND=zenoh as its clients; both
#     arms report joint states over Zenoh and the loop runs without a fault.
# Cleans up its containers and processes on every exit; exits non-zero on any failure.
# --fresh rebuilds the base and every layer (a cold run); --rm-image drops the test image.
set -euo pipefail
shopt -s inherit_errexit
cd "$(dirname "$0")/.."
repo=$(pwd)

base_image=localhost/replica-test-base:bookworm
image=localhost/replica:test
base_recipe="debootstrap minbase bookworm python3 python3-venv ca-certificates v1"
base_max_age_s=$((7 * 24 * 3600))
health_timeout_s=240
fresh=0 rm_image=0 clean=0 timeout_s=2700

while [ $# -gt 0 ]; do
  case "$1" in
    --fresh) fresh=1 ;;
    --rm-image) rm_image=1 ;;
    --clean) clean=1 ;;
    --timeout) timeout_s="${2:?--timeout needs seconds}"; shift ;;
    *) echo "test-image.sh: unknown argument '$1' (known: --fresh --rm-image --clean --timeout S)" >&2
       exit 2 ;;
  esac
  shift
done

# Bound the whole run: timeout(1) signals this script's process group, the trap cleans up.
if [ -z "${_REPLICA_TEST_IMAGE_BOUNDED:-}" ]; then
  export _REPLICA_TEST_IMAGE_BOUNDED=1
  args=()
  [ "$fresh" = 1 ] && args+=(--fresh)
  [ "$rm_image" = 1 ] && args+=(--rm-image)
  [ "$clean" = 1 ] && args+=(--clean)
  set +e
  timeout --kill-after=30 "$timeout_s" bash "$0" "${args[@]}"
  rc=$?
  set -e
  [ "$rc" = 124 ] && echo "test-image.sh: FAIL: gave up after ${timeout_s} s" >&2
  exit "$rc"
fi

log() { printf '[test-image %s] %s\n' "$(date -u +%H:%M:%S)" "$*"; }
fail() { printf '[test-image] FAIL: %s\n' "$*" >&2; exit 1; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

[ "$(id -u)" = 0 ] || fail "run as root (buildah --isolation chroot and debootstrap need it)"

if [ "$clean" = 1 ]; then
  buildah rmi -f "$image" "$base_image" >/dev/null 2>&1 || true
  buildah rmi --prune >/dev/null 2>&1 || true
  log "removed $image, $base_image and dangling build layers"
  exit 0
fi

t_start=$(now)
need=()
for tool in buildah:buildah podman:podman debootstrap:debootstrap; do
  command -v "${tool%%:*}" >/dev/null 2>&1 || need+=("${tool##*:}")
done
if [ "${#need[@]}" -gt 0 ]; then
  log "installing ${need[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
python3 -c 'import sys; assert sys.version_info >= (3, 8)' || fail "python3 is needed on the host"

work=$(mktemp -d /tmp/replica-test-image.XXXXXX)
containers=()
building=""   # while buildah bud runs: the working containers that existed before it
bg_pids=()    # process groups started here (setsid), stopped newest first on exit
server_pid=""

start_bg() {  # $1: log file, then the command; sets bg_pid
  local log_file=$1
  shift
  setsid "$@" > "$log_file" 2>&1 &
  bg_pid=$!
  bg_pids+=("$bg_pid")
}
stop_bg() {  # $1: pid of a group leader from start_bg (buildah run and all it started)
  local pid=$1
  kill -TERM -- "-$pid" 2>/dev/null || true
  for _ in $(seq 1 60); do
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.5
  done
  kill -KILL -- "-$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
}
stop_server() {
  [ -n "$server_pid" ] || return 0
  stop_bg "$server_pid"
  server_pid=""
}
cleanup() {
  local rc=$?
  set +e
  for ((i = ${#bg_pids[@]} - 1; i >= 0; i--)); do stop_bg "${bg_pids[i]}"; done
  for c in "${containers[@]}"; do buildah rm "$c" >/dev/null 2>&1; done
  if [ -n "$building" ]; then
    # An interrupted `buildah bud` leaves its working containers behind: drop the new ones.
    for c in $(buildah containers -q 2>/dev/null); do
      grep -qx "$c" <<< "$building" || buildah rm "$c" >/dev/null 2>&1
    done
  fi
  [ "$rm_image" = 1 ] && buildah rmi -f "$image" >/dev/null 2>&1
  rm -rf "$work"
  [ "$rc" = 0 ] || log "failed (exit $rc)"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 143' TERM INT

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

# --- 1. base ---------------------------------------------------------------------------------
t0=$(now)
base_ok=0
if [ "$fresh" = 0 ] && podman image exists "$base_image"; then
  recipe=$(podman image inspect --format '{{ index .Labels "replica.base.recipe" }}' "$base_image")
  created=$(podman image inspect --format '{{ .Created.Unix }}' "$base_image")
  if [ "$recipe" = "$base_recipe" ] && [ $(($(date +%s) - created)) -lt "$base_max_age_s" ]; then
    base_ok=1
  fi
fi
if [ "$base_ok" = 1 ]; then
  log "base: reusing $base_image"
else
  # The host's Debian mirror (none written here: debootstrap's default otherwise).
  mirror=$(sed -n 's/^URIs:[[:space:]]*\([^[:space:]]*\/debian\)[[:space:]]*$/\1/p' \
             /etc/apt/sources.list.d/debian.sources 2>/dev/null | head -n 1)
  log "base: debootstrap bookworm ${mirror:-(default mirror)}"
  rootfs="$work/rootfs"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$rootfs" ${mirror:+"$mirror"} > "$work/debootstrap.log" 2>&1 \
    || { tail -n 20 "$work/debootstrap.log" >&2; fail "debootstrap"; }
  if [ -f /etc/apt/sources.list.d/debian.sources ] \
     && grep -q '^Suites:.*bookworm' /etc/apt/sources.list.d/debian.sources; then
    # Updates and security too, as official images have them.
    cp /etc/apt/sources.list.d/debian.sources "$rootfs/etc/apt/sources.list.d/"
    rm -f "$rootfs/etc/apt/sources.list"
  fi
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" -c . | podman import \
    --change "LABEL replica.base.recipe=\"$base_recipe\"" --change 'CMD ["python3"]' \
    - "$base_image" > "$work/import.log" 2>&1 || { cat "$work/import.log" >&2; fail "podman import"; }
  rm -rf "$rootfs"
fi
t_base=$(since "$t0")
log "base: ${t_base} s"

# --- 2. build --------------------------------------------------------------------------------
t0=$(now)
ca=/etc/ssl/certs/ca-certificates.crt
mounts=()
[ -f "$ca" ] && mounts+=(-v "$ca:$ca:ro")
cache=(--layers)
[ "$fresh" = 1 ] && cache+=(--no-cache)
log "build: buildah bud -f docker/Dockerfile --build-arg BASE=$base_image"
building="$(buildah containers -q)"$'\n'"-"  # "-": never empty
buildah bud --isolation chroot "${cache[@]}" --format docker "${mounts[@]}" \
  --build-arg "BASE=$base_image" -f docker/Dockerfile -t "$image" "$repo" \
  > "$work/build.log" 2>&1 || { tail -n 40 "$work/build.log" >&2; fail "buildah bud"; }
building=""
t_build=$(since "$t0")
size=$(podman image inspect --format '{{ .Size }}' "$image")
log "build: ${t_build} s, image $((size / 1000000)) MB"

# --- 3. image config -------------------------------------------------------------------------
buildah inspect --type image "$image" > "$work/inspect.json"
python3 - "$work/inspect.json" <<'PY' || fail "image config"
import json, sys
c = json.load(open(sys.argv[1]))["Docker"]["config"]
want = {
    "User": "replica",
    "Entrypoint": ["/usr/local/bin/replica-entrypoint"],
    "Cmd": ["replica", "serve"],
}
for key, value in want.items():
    assert c.get(key) == value, f"{key} is {c.get(key)!r}, expected {value!r}"
assert set(c["ExposedPorts"]) == {"8000/tcp"}, c["ExposedPorts"]
assert set(c["Volumes"]) == {"/data"}, c["Volumes"]
assert c["Healthcheck"]["Test"] == ["CMD", "/usr/local/bin/replica-healthcheck"], c["Healthcheck"]
env = dict(e.split("=", 1) for e in c["Env"])
assert env["REPLICA_HOST"] == "0.0.0.0" and env["REPLICA_DATA_DIR"] == "/data", env
print("[test-image] ok: user, entrypoint, command, ports, /data, HEALTHCHECK, env")
PY

# --- 4. entrypoint guard, user ---------------------------------------------------------------
new_container() {  # prints the name of a new working container of the image
  local c
  c=$(buildah from "$image") || return 1
  # buildah run would put a fresh anonymous volume over the image's VOLUME and hide a -v bind
  # on the same path; dropping the volume from this container's config lets /data bind.
  buildah config --volume /data- "$c" || return 1
  echo "$c"
}
ctr=$(new_container)
containers+=("$ctr")
run() { buildah run --isolation chroot "$@"; }
uid=$(run "$ctr" -- id -u)
[ "$uid" = 10001 ] || fail "the container runs as uid $uid, expected 10001 (replica)"
log "ok: runs as uid $uid"
set +e
run "$ctr" -- /usr/local/bin/replica-entrypoint > "$work/refuse.log" 2>&1
rc=$?
set -e
grep -q "refusing to start" "$work/refuse.log" && [ "$rc" = 78 ] \
  || { cat "$work/refuse.log" >&2; fail "entrypoint started without a token (exit $rc)"; }
log "ok: entrypoint refuses 0.0.0.0 without a token (exit 78)"
run "$ctr" -- replica --help > "$work/help.log" 2>&1 || { cat "$work/help.log" >&2; fail "replica --help"; }
log "ok: replica --help"

# --- 5. serve --------------------------------------------------------------------------------
token=$(python3 -c 'import secrets; print(secrets.token_hex(24))')
mkdir -p "$work/data"
chown 10001:10001 "$work/data"
port=$(free_port)
ui_port=$(free_port)
base_url="http://127.0.0.1:$port"

start_server() {  # $1: container, $2: log file, $3: data folder, then extra buildah run flags
  local c=$1 log_file=$2 data=$3
  shift 3
  start_bg "$log_file" buildah run --isolation chroot \
    --env "REPLICA_API_TOKEN=$token" --env "REPLICA_PORT=$port" --env "REPLICA_UI_PORT=$ui_port" \
    -v "$data:/data" "$@" "$c" -- /usr/local/bin/replica-entrypoint
  server_pid=$bg_pid
  python3 docker/smoke.py wait "$base_url" "$health_timeout_s" "$server_pid" \
    || { tail -n 40 "$log_file" >&2; fail "replica serve did not become healthy"; }
}

t0=$(now)
log "serve: replica serve on 127.0.0.1:$port (UI $ui_port)"
start_server "$ctr" "$work/serve.log" "$work/data"
t_ready=$(since "$t0")
log "serve: healthy after ${t_ready} s"
# The image's own HEALTHCHECK command, run in the same container as the server.
run "$ctr" -- /usr/local/bin/replica-healthcheck || fail "the image's HEALTHCHECK command failed"
log "ok: HEALTHCHECK command exits 0"
python3 docker/smoke.py api "$base_url" "$token" "$work/state.json" \
  || { tail -n 40 "$work/serve.log" >&2; fail "REST checks"; }
stop_server
[ -f "$work/data/replica.sqlite3" ] || fail "no replica.sqlite3 in /data"
[ "$(stat -c %u "$work/data/replica.sqlite3")" = 10001 ] || fail "replica.sqlite3 not owned by replica"
log "ok: stopped; /data/replica.sqlite3 owned by replica"

# --- 6. upgrade: a new container on the same /data -------------------------------------------
ctr2=$(new_container)
containers+=("$ctr2")
start_server "$ctr2" "$work/serve2.log" "$work/data"
python3 docker/smoke.py persists "$base_url" "$token" "$work/state.json" \
  || { tail -n 40 "$work/serve2.log" >&2; fail "data did not survive a new container"; }
stop_server

# --- 7. the compose wiring over Zenoh: router, robot-sim, replica on the zenoh backend -------
# zenohd's image cannot run here; a Zenoh session in router mode (in the image) stands in.
zport=$(free_port)
router="tcp/127.0.0.1:$zport"
log "zenoh: router on $router, robot-sim and replica as its clients (as in compose.yaml)"
start_bg "$work/router.log" buildah run --isolation chroot "$ctr2" -- python -c "
import time
from sim.zenoh_session import ZenohConfig, open_session
session = open_session(ZenohConfig(mode='router', listen=('$router',)))
time.sleep(3600)"
sleep 2
start_bg "$work/robot-sim.log" buildah run --isolation chroot "$ctr2" -- \
  /usr/local/bin/replica-entrypoint replica robot-sim --zenoh-mode client \
  --zenoh-connect "$router" --robots left_arm,right_arm
mkdir -p "$work/data-zenoh"
chown 10001:10001 "$work/data-zenoh"
start_server "$ctr2" "$work/serve-zenoh.log" "$work/data-zenoh" \
  --env REPLICA_BACKEND=zenoh --env REPLICA_ZENOH__MODE=client \
  --env "REPLICA_ZENOH__CONNECT=[\"$router\"]"
python3 docker/smoke.py zenoh "$base_url" "$token" 90 \
  || { tail -n 30 "$work/serve-zenoh.log" "$work/robot-sim.log" >&2; fail "Zenoh wiring"; }
stop_server

t_total=$(since "$t_start")
log "PASS: base ${t_base} s, build ${t_build} s, first healthy ${t_ready} s, total ${t_total} s"
