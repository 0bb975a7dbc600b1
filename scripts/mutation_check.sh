#!/usr/bin/env bash
# Apply mutants one at a time (mutmut apply, from this tree's .mutants/) to a scratch copy of
# the tree and run the given tests on each: whether new tests kill the survivors of the last
# `scripts/mutation.sh` run, without mutmut's stats rerun. Only for source files unchanged
# since that run (mutmut apply writes the mutated file as the run saw it).
#
#   .venv/bin/mutmut results --all true | grep survived | cut -d: -f1 \
#     | bash scripts/mutation_check.sh tests/sim/test_safety.py
#
# Prints "killed NAME: the first failing test" or "SURVIVES NAME" per mutant.
set -uo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
[ "$#" -gt 0 ] || { echo "mutation_check.sh: give the tests to run (pytest arguments)" >&2; exit 2; }
[ -d "$repo/.mutants" ] || { echo "mutation_check.sh: no .mutants/ (run scripts/mutation.sh first)" >&2; exit 2; }
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
(cd "$repo" && tar --exclude=.git --exclude=.venv -cf - .) | tar -xf - -C "$scratch"
cd "$scratch" || exit 2
export MUJOCO_GL="${MUJOCO_GL:-egl}"
while read -r name; do
  [ -n "$name" ] || continue
  file="$(echo "${name%%.x*}" | tr . /).py"
  cp "$repo/$file" "$file"
  if ! "$repo/.venv/bin/mutmut" apply "$name" > "$scratch/apply.log" 2>&1 || cmp -s "$repo/$file" "$file"; then
    echo "NOT APPLIED $name: $(tail -1 "$scratch/apply.log")"
  elif timeout 600 "$repo/.venv/bin/python" -m pytest -x -q -p no:cacheprovider "$@" > "$scratch/last.log" 2>&1; then
    echo "SURVIVES $name"
  else
    echo "killed $name: $(grep -m1 -E '^(FAILED|ERROR)' "$scratch/last.log" | cut -c1-160)"
  fi
  cp "$repo/$file" "$file"
done
