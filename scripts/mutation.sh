#!/usr/bin/env bash
# Mutation testing of the safety code with mutmut ([tool.mutmut] in pyproject.toml), one
# module at a time, each capped in time; not part of the default test run (docs/testing.md).
#
#   bash scripts/mutation.sh                    # every module below
#   bash scripts/mutation.sh sim.safety auth    # some of them
#
# MUTATION_CAP_S: time cap per module [s] (default 1800). MUTATION_CHILDREN: mutants run at
# once (default 1: the machine's cores are shared). Prints the surviving mutants per module;
# `.venv/bin/mutmut show NAME` shows one. Results stay in .mutants/ (reused on the next run).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/mutmut ] || .venv/bin/python -m pip install -q -e '.[dev,mutation]'
export MUJOCO_GL="${MUJOCO_GL:-egl}"
cap="${MUTATION_CAP_S:-1800}"
children="${MUTATION_CHILDREN:-1}"

# module -> the functions mutated (mutmut names: module.x_function, module.xǁClassǁmethod):
# the decisions of the safety code, not its plumbing (logging, snapshots, statistics).
declare -A globs=(
  [sim.safety]="sim.safety.*"
  [sim.loop]="sim.loop.xǁControlLoopǁestop__* sim.loop.xǁControlLoopǁengage__* sim.loop.xǁControlLoopǁdisengage__* sim.loop.xǁControlLoopǁreset__* sim.loop.xǁControlLoopǁ_admit__* sim.loop.xǁControlLoopǁ_on_fault__*"
  [sim.zenoh_backend]="sim.zenoh_backend.xǁZenohBackendǁ_update_fault__* sim.zenoh_backend.xǁZenohBackendǁ_send_zero__* sim.zenoh_backend.xǁZenohBackendǁ_gap__* sim.zenoh_backend.xǁZenohBackendǁread_state__* sim.zenoh_backend.xǁZenohBackendǁsend_joint_velocities__*"
  [auth]="server.auth.*"
  [store]="server.store.*"
  [teleop]="server.services.teleop.xǁTeleopServiceǁ_admit__*"
  [sim.core]="sim.core.xǁControlCoreǁstep__* sim.core.xǁControlCoreǁ_apply__* sim.core.xǁControlCoreǁ_on_fault__* sim.core.xǁControlCoreǁ_set_target__* sim.core.xǁControlCoreǁcheck_target__* sim.core.xǁControlCoreǁfault_now__*"
  [sim.controller]="sim.controller.node.xǁControllerNodeǁ_publish__* sim.controller.node.xǁControllerNodeǁ_apply__* sim.controller.node.xǁControllerNodeǁ_on_server_alive__* sim.controller.node.xǁControllerNodeǁ_on_heartbeat__* sim.controller.node.xǁControllerNodeǁ_trip__* sim.controller.node.xǁ_Outboxǁoffer__*"
)
order=(sim.safety auth store teleop sim.zenoh_backend sim.loop sim.core sim.controller)
[ "$#" -gt 0 ] && order=("$@")

for m in "${order[@]}"; do
  [ -n "${globs[$m]:-}" ] || { echo "mutation.sh: unknown module '$m' (known: ${!globs[*]})" >&2; exit 2; }
done

mkdir -p .mutants
# mutmut forks each mutant's test run from the process that collected the stats, and Zenoh's
# runtime does not survive a fork: a parent that ran the stats' Zenoh tests hangs every mutant
# it forks (each then "times out", counted as killed). So the stats (all of them, or the
# tests changed since) are collected here, in a process of their own, which then runs one
# mutant whose tests use no Zenoh (fault_now: test_core and a failing MuJoCo backend); the
# runs below load them.
echo "== stats"
.venv/bin/mutmut run "sim.core.xǁControlCoreǁfault_now__mutmut_1" > .mutants/log-stats.txt 2>&1 || {
  echo "mutation.sh: collecting the stats failed (see .mutants/log-stats.txt)" >&2; exit 2; }
for m in "${order[@]}"; do
  echo "== $m (cap ${cap} s)"
  start=$(date +%s)
  # shellcheck disable=SC2086  # the globs are separate arguments
  if timeout --kill-after=30 "$cap" .venv/bin/mutmut run --max-children "$children" ${globs[$m]} \
      > ".mutants/log-$m.txt" 2>&1; then
    status="finished"
  else
    status="stopped (exit $?; see .mutants/log-$m.txt)"
  fi
  echo "   $status after $(( $(date +%s) - start )) s"
  .venv/bin/python scripts/mutation_report.py ${globs[$m]}
done
