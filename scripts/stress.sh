#!/usr/bin/env bash
# The default suite RUNS times in a row (default 5) while one busy process per core keeps
# every core at 100 %: the suite must not need an idle machine. Stops at the first failing
# run. Logs in $REPLICA_STRESS_LOGS (default: a new folder under /tmp), one file per run.
# Extra arguments after RUNS go to pytest, e.g. `bash scripts/stress.sh 2 tests/sim`.
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
[ "$#" -gt 0 ] && shift
case "$runs" in
  '' | *[!0-9]*) echo "stress.sh: RUNS must be a whole number, got '$runs'" >&2; exit 2 ;;
esac
logs="${REPLICA_STRESS_LOGS:-$(mktemp -d /tmp/replica-stress.XXXXXX)}"
mkdir -p "$logs"
bash scripts/setup.sh --dev >"$logs/setup.log" 2>&1
# Each burner spins at the default nice value and leaves as soon as this script is gone
# (it checks its parent every ~50 ms), so a killed run leaves no load behind.
burn='import os
parent = os.getppid()
while os.getppid() == parent:
    for _ in range(200_000):
        pass'
burners=()
for _ in $(seq "$(nproc)"); do
  python3 -c "$burn" &
  burners+=("$!")
done
run=""
# A stopped stress run stops everything it started: the burners and the suite's whole group.
trap 'kill "${burners[@]}" 2>/dev/null || true; [ -z "$run" ] || kill -- "-$run" 2>/dev/null || true' EXIT
trap 'exit 130' INT TERM
echo "stress.sh: $runs runs of the default suite beside $(nproc) busy processes; logs in $logs"
for i in $(seq "$runs"); do
  start=$(date +%s)
  REPLICA_TEST_IMAGE=0 setsid bash scripts/test.sh "$@" >"$logs/run-$i.log" 2>&1 &
  run=$!
  if wait "$run"; then
    run=""
    echo "run $i passed in $(($(date +%s) - start)) s: $(tail -n 1 "$logs/run-$i.log")"
  else
    run=""
    echo "run $i FAILED after $(($(date +%s) - start)) s (log: $logs/run-$i.log):"
    grep -E '^(FAILED|ERROR) ' "$logs/run-$i.log" || tail -n 5 "$logs/run-$i.log"
    exit 1
  fi
done
