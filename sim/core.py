"""`ControlCore`: one tick of the controller as a pure step, no thread, clock or I/O (a clock
only times its own parts, `StepOutput.parts_s`: nothing it decides depends on it).

    output = core.step(inputs, joint_states, dt)   # -> commands, gripper, snapshot

The split moveit_servo makes between `Servo::getNextJointState` (the maths of one cycle) and
`servo_node` (timers, topics): everything that decides what the arms do lives here and can be
driven tick by tick by a test; the runners (`sim.ControlLoop` in-process, `sim.controller` as
its own process over Zenoh) own the thread, the clock, OS tuning and the robot I/O.

Each step:

1. apply the inputs that arrived since the previous step, in order: commands (engage,
   disengage, e-stop, reset), map changes, the newest primary target, gripper commands, a
   fault the runner saw (backend, server silent);
2. forward kinematics of the measured joint states; each arm's target (the primary's from the
   operator, a follower's through its map, blended after engaging or a map switch, clamped to
   its workspace);
3. one QP for all arms with the velocity feed-forward; the speed limiter scales every command
   by one factor; the watchdog, disengage, e-stop and faults override it;
4. the joint velocities to send and an immutable `LoopSnapshot`.

The state machine (engaged, e-stop latch, fault codes) exists only here.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.backend import JointState
from sim.config import CellConfig
from sim.errors import SimError, TargetError
from sim.faults import Fault
from sim.ik import IkSolver
from sim.loop_config import LoopConfig
from sim.poses import (
    mat_to_wxyz,
    norm3,
    quat_conj_wxyz,
    quat_log_wxyz,
    quat_mul_wxyz,
    rotate_wxyz,
    slerp_wxyz,
    transform_point,
)
from sim.safety import (
    SpeedLimiter,
    Workspace,
    arm_workspace,
    check_pose,
    smoothstep,
    smoothstep_rate,
)
from sim.snapshot import LoopSnapshot, RobotSnapshot, frozen_array

__all__ = [
    "Command",
    "ControlCore",
    "MapInput",
    "StepInputs",
    "StepOutput",
    "TargetInput",
    "Timing",
    "apply_map",
    "model_cell",
]


class Command(enum.Enum):
    """Operator commands of the state machine."""

    ENGAGE = "engage"
    DISENGAGE = "disengage"
    ESTOP = "estop"
    RESET = "reset"


@dataclass(frozen=True)
class TargetInput:
    """A primary target: position (3,) [m], wxyz (4,) in the primary workspace frame (already
    checked with `ControlCore.check_target`). seq: the sender's sequence number. stamp_s: the
    sender's `time.time()` when it made the target (NaN: unknown). received_s: when the runner
    received it, on the runner's clock (the velocity estimate uses the spacing of these)."""

    position: np.ndarray
    wxyz: np.ndarray
    seq: int = 0
    stamp_s: float = math.nan
    received_s: float = 0.0
    source: str | None = None
    """Who set it ("api", "ui", ...), shown in snapshots; None: unknown."""
    received_wall_s: float = math.nan
    """`time.time()` when the runner received it (NaN: unknown)."""


@dataclass(frozen=True)
class MapInput:
    """Make `map` (a `mapping.Map`, admitted by the runner; None: identity) follower `robot`'s."""

    robot: str
    map: Any
    map_id: Any = None


@dataclass(frozen=True)
class Timing:
    """The runner's measurements, copied into the snapshot."""

    rate_hz: float = 0.0
    tick_p50_ms: float = 0.0
    tick_p99_ms: float = 0.0
    deadline_misses: int = 0
    last_tick_ms: float = 0.0
    running: bool = False
    stamp_s: float = 0.0


@dataclass(frozen=True)
class StepInputs:
    """What arrived since the previous step. `fault`: a fault the runner saw (code, detail),
    e.g. (Fault.BACKEND, "right_arm: joint states stale ...")."""

    target: TargetInput | None = None
    commands: tuple[Command, ...] = ()
    maps: tuple[MapInput, ...] = ()
    gripper: Mapping[str, float] = field(default_factory=dict)
    feedforward: bool | None = None
    fault: tuple[Fault, str] | None = None
    timing: Timing = field(default_factory=Timing)


@dataclass(frozen=True)
class StepOutput:
    """commands: robot -> (6,) joint velocities [rad/s] to send now; gripper: robot ->
    closure to send; snapshot: the state after this step; parts_s: the compute time of this
    step's parts [s] (`STEP_PARTS`; a part that did not run is 0)."""

    commands: Mapping[str, np.ndarray]
    gripper: Mapping[str, float]
    snapshot: LoopSnapshot
    parts_s: Mapping[str, float] = field(default_factory=dict)


STEP_PARTS = ("ik_fk", "maps", "ik_solve", "output")
"""The timed parts of a step: forward kinematics of every arm, the followers' maps (with map
blends), the QP, and building the snapshot; the rest of a step is the core's own Python."""


@dataclass
class _Blend:
    """A target moving from a fixed start pose (or an old map) to the live one."""

    t0_s: float
    duration_s: float
    start_p: np.ndarray | None = None
    start_q: np.ndarray | None = None
    old_map: Any = None
    old_map_id: Any = None

    def weight(self, t_s: float) -> tuple[float, float]:
        """(w, dw/dt) at loop time t_s; w = 1 when done."""
        if self.duration_s <= 0:
            return 1.0, 0.0
        x = (t_s - self.t0_s) / self.duration_s
        return smoothstep(x), smoothstep_rate(x) / self.duration_s


@dataclass
class _Arm:
    name: str
    role: str
    T_world_ws: np.ndarray
    T_ws_world: np.ndarray
    q_world_ws: np.ndarray
    q_ws_world: np.ndarray
    workspace: Workspace
    map: Any = None
    map_id: Any = None
    map_blend: _Blend | None = None
    engage_blend: _Blend | None = None
    last_cmd: np.ndarray = field(default_factory=lambda: np.zeros(6))
    fault: str | None = None
    gripper_last: float = float("nan")


def model_cell(cell: CellConfig, arms: tuple[str, ...]) -> CellConfig:
    """The sub-cell of `arms` for building the IK model and a twin. The model builders need
    one primary: a subset without the cell's primary gets its first arm labelled primary
    (roles for control always come from the full cell)."""
    import dataclasses

    if tuple(arms) == cell.names:
        return cell
    chosen = [cell.arm(n) for n in arms]
    if not any(a.role == "primary" for a in chosen):
        chosen[0] = dataclasses.replace(chosen[0], role="primary")
    return CellConfig(arms=tuple(chosen))


class ControlCore:
    """The controller of `arms` (default: every arm) of `cell` (see the module docstring).

    Not thread-safe: one owner calls `step`. `check_target` and the read-only properties may be
    called from any thread.
    """

    def __init__(
        self,
        cell: CellConfig,
        config: LoopConfig | None = None,
        *,
        arms: tuple[str, ...] | None = None,
        ik_model: Any = None,
    ) -> None:
        self.cell = cell
        self.config = cfg = config if config is not None else LoopConfig()
        self.dt_s = cfg.dt_s
        names = cell.names if arms is None else tuple(arms)
        unknown = [n for n in names if n not in cell.names]
        if not names or unknown or len(set(names)) != len(names):
            raise SimError(
                f"arms: need distinct arms of the cell {list(cell.names)}, got {list(names)}"
            )
        self.arm_names = names
        self._ik = IkSolver(
            model_cell(cell, names),
            kp=cfg.kp,
            dt_s=self.dt_s,
            damping=cfg.ik_damping,
            orientation_cost=cfg.orientation_cost,
            max_joint_speed_rps=cfg.max_joint_speed_rps * cfg.hard_joint_speed_factor,
            model=ik_model,
        )
        self._arms: dict[str, _Arm] = {}
        for name in names:
            self._arms[name] = _make_arm(cell.arm(name), cfg)
        self._primary = cell.primary.name
        self._primary_ws = _make_arm(cell.primary, cfg).workspace
        # Maps are admitted over the primary's box (their domain); each arm clamps to its own.
        self.admission_box = cell.primary.box_or(cfg.workspace_lo_m, cfg.workspace_hi_m)
        self._drives_primary = self._primary in self._arms
        self._limiter = SpeedLimiter(
            cfg.max_speed_mps, cfg.max_joint_speed_rps, cfg.limiter_release_s
        )
        # The state machine.
        self._engaged = False
        self._estop = False
        self._fault: tuple[Fault, str] | None = None
        self._engage_request = False
        self._feedforward = cfg.feedforward
        # The primary target and its velocity estimate.
        self._target_p: np.ndarray | None = None
        self._target_q: np.ndarray | None = None
        self._target_t = -np.inf
        self._target_seq = -1
        self._target_stamp_s = math.nan
        self._target_received_s = math.nan
        self._target_source: str | None = None
        self._target_wall_s = math.nan
        self._target_v_raw = np.zeros(3)
        self._target_w_raw = np.zeros(3)
        self._target_interval_s = 0.0
        self._ref_stamp = -np.inf
        self._ref_p = np.zeros(3)
        self._ref_q = np.array([1.0, 0.0, 0.0, 0.0])
        # Tick state.
        self._t = 0.0
        self._seq = 0
        self._parts: dict[str, float] = dict.fromkeys(STEP_PARTS, 0.0)
        self._fault_kept = False  # a fault_now one: not cleared by states flowing again
        self._v_ff = np.zeros(3)
        self._w_ff = np.zeros(3)
        self._stopping_t0: float | None = None
        self._stop_cmd: dict[str, np.ndarray] = {}
        self._watchdog_tripped = False
        self._dt = self.dt_s

    # ------------------------------------------------------------------ read-only views
    @property
    def primary(self) -> str:
        return self._primary

    @property
    def estop_latched(self) -> bool:
        return self._estop

    @property
    def engaged(self) -> bool:
        return self._engaged

    @property
    def loop_time_s(self) -> float:
        return self._t

    @property
    def feedforward(self) -> bool:
        return self._feedforward

    @property
    def target_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """The primary target's velocity estimated from the targets' spacing, before the
        feed-forward filter: linear [m/s] (capped at 4x max_speed_mps) and angular [rad/s],
        both in the primary's workspace frame."""
        return self._target_v_raw.copy(), self._target_w_raw.copy()

    @property
    def feedforward_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """The filtered feed-forward of the primary target (what the IK is given before the
        maps): linear [m/s] and angular [rad/s]; zero input once the target is stale."""
        return self._v_ff.copy(), self._w_ff.copy()

    def role(self, robot: str) -> str | None:
        arm = self._arms.get(robot)
        return None if arm is None else arm.role

    def map_of(self, robot: str) -> Any:
        arm = self._arms.get(robot)
        return None if arm is None else arm.map

    def target(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._target_p is None or self._target_q is None:
            return None
        return self._target_p, self._target_q

    def check_target(self, position: Any, wxyz: Any) -> tuple[np.ndarray, np.ndarray]:
        """(p, q) checked: finite, unit quaternion, inside the primary's box and reach; raises
        TargetError naming the problem."""
        p, q = check_pose(position, wxyz)
        why = self._primary_ws.violation(p, q)
        if why is not None:
            raise TargetError(f"target: {self._primary} {why}")
        return p, q

    def clamp_to_primary_box(self, p: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
        """The nearest position the primary's box and reach allow."""
        return self._primary_ws.clamp(p, wxyz)

    def initial_snapshot(self, stamp_s: float = 0.0) -> LoopSnapshot:
        robots = {
            robot: RobotSnapshot(
                role=arm.role,
                map_id=arm.map_id,
                target_position=None,
                target_wxyz=None,
                actual_position=None,
                actual_wxyz=None,
                joint_positions=None,
                speed_mps=0.0,
                limited=False,
                tracking_error_m=None,
            )
            for robot, arm in self._arms.items()
        }
        return LoopSnapshot(
            engaged=False,
            estop=False,
            fault=None,
            rate_hz=0.0,
            tick_p99_ms=0.0,
            deadline_misses=0,
            stamp_s=stamp_s,
            seq=0,
            robots=robots,
            feedforward=self._feedforward,
        )

    # ------------------------------------------------------------------ the step
    def step(
        self, inputs: StepInputs, joint_states: Mapping[str, JointState], dt: float
    ) -> StepOutput:
        """One tick (see the module docstring). `joint_states` must hold every arm unless
        `inputs.fault` says why not."""
        cfg = self.config
        self._dt = float(dt)
        self._parts = dict.fromkeys(STEP_PARTS, 0.0)
        self._apply(inputs)
        engage_request = self._engage_request
        self._engage_request = False
        grip = {r: float(c) for r, c in inputs.gripper.items() if r in self._arms}
        for r, c in grip.items():
            self._arms[r].gripper_last = c

        if inputs.fault is not None or any(r not in joint_states for r in self._arms):
            code, detail = inputs.fault or (Fault.BACKEND, "no joint state")
            self._on_fault(code, detail)
            return self._output(inputs, joint_states, {}, {}, 1.0, None, self._zeros(), grip)
        t0 = time.perf_counter()
        try:
            self._ik.set_joint_positions({r: joint_states[r].positions for r in self._arms})
        except (SimError, ValueError, KeyError) as exc:
            self._on_fault(Fault.BACKEND, str(exc))
            return self._output(inputs, joint_states, {}, {}, 1.0, None, self._zeros(), grip)
        finally:
            self._parts["ik_fk"] = time.perf_counter() - t0
        if self._fault is not None and self._fault[0] is Fault.BACKEND and not self._fault_kept:
            # The arms answer again: say so, but stay disengaged until engage(). (A latched
            # e-stop is never here: _on_fault leaves it the headline.)
            self._fault = None
        actual: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for robot, arm in self._arms.items():
            p_w, q_w = self._ik.tcp_pose(robot)
            actual[robot] = (
                transform_point(arm.T_ws_world, p_w),
                rotate_wxyz(arm.q_ws_world, q_w),
            )

        target_p, target_q = self._target_p, self._target_q
        target_age = self._t - self._target_t
        # Feed-forward velocity estimate of the primary target (filtered, zero when stale).
        stale = target_age > max(3.0 * self._target_interval_s, 0.05) or target_p is None
        v_in = np.zeros(3) if stale else self._target_v_raw
        w_in = np.zeros(3) if stale else self._target_w_raw
        alpha = 1.0 if cfg.feedforward_filter_s <= 0 else min(1.0, dt / cfg.feedforward_filter_s)
        self._v_ff = self._v_ff + alpha * (v_in - self._v_ff)
        self._w_ff = self._w_ff + alpha * (w_in - self._w_ff)

        targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        commands: dict[str, np.ndarray]  # every branch below sets it
        scale, limited_by = 1.0, None
        engaged, estop = self._engaged, self._estop
        tracking = engaged and not estop and target_p is not None
        if engaged and target_p is None and self._drives_primary:
            # Engaged before any target: hold the primary where it is.
            self._target_p, self._target_q = actual[self._primary]
            self._target_t = self._t
            target_p, target_q = actual[self._primary]
            tracking, target_age = True, 0.0
        if tracking and target_age > cfg.watchdog_timeout_s:
            self._watchdog_tripped = True
            if self._fault is None:  # also after an engage() that cleared an older trip
                self._fault = (
                    Fault.WATCHDOG,
                    f"no primary target for {target_age:.3f} s "
                    f"(timeout {cfg.watchdog_timeout_s} s); arms stopped",
                )
            tracking = False
        elif tracking and self._watchdog_tripped:
            # Targets are back: resume from where the arms stopped, without a jump.
            self._watchdog_tripped = False
            if self._fault is not None and self._fault[0] is Fault.WATCHDOG:
                self._fault = None
            engage_request = True

        if estop:
            commands = self._zeros()
            self._stopping_t0 = None
            self._limiter.reset()
        elif tracking:
            assert target_p is not None and target_q is not None
            self._stopping_t0 = None
            if engage_request:
                for robot, arm in self._arms.items():
                    arm.engage_blend = _Blend(
                        t0_s=self._t,
                        duration_s=cfg.engage_blend_s,
                        start_p=actual[robot][0].copy(),
                        start_q=actual[robot][1].copy(),
                    )
                self._limiter.reset()
            try:
                targets, ff = self._targets(target_p, target_q, self._feedforward)
                world_t, world_ff = {}, {}
                for robot, (p, q) in targets.items():
                    arm = self._arms[robot]
                    world_t[robot] = (
                        transform_point(arm.T_world_ws, p),
                        rotate_wxyz(arm.q_world_ws, q),
                    )
                    if robot in ff:
                        R = arm.T_world_ws[:3, :3]
                        world_ff[robot] = (R @ ff[robot][0], R @ ff[robot][1])
                t0 = time.perf_counter()
                result = self._ik.solve(world_t, world_ff)  # {}: no feed-forward
                self._parts["ik_solve"] = time.perf_counter() - t0
            except Exception as exc:
                self._on_fault(Fault.CONTROL, f"{type(exc).__name__}: {exc}")
                return self._output(
                    inputs, joint_states, actual, {}, 1.0, None, self._zeros(), grip
                )
            speeds = {r: norm3(v) for r, v in result.tcp_velocity.items()}
            joint = {r: float(np.abs(v).max()) for r, v in result.velocities.items()}
            scale, limited_by = self._limiter.update(speeds, joint, dt)
            commands = {r: v * scale for r, v in result.velocities.items()}
        else:
            # Disengaged or watchdog: ramp the last command down to zero.
            if self._stopping_t0 is None:
                self._stopping_t0 = self._t
                self._stop_cmd = {r: a.last_cmd.copy() for r, a in self._arms.items()}
            k = max(0.0, 1.0 - (self._t - self._stopping_t0) / cfg.stop_decel_s)
            commands = {r: self._stop_cmd[r] * k for r in self._arms}
            self._limiter.reset()
            for arm in self._arms.values():
                arm.engage_blend = None
        for robot, cmd in commands.items():
            self._arms[robot].last_cmd = cmd
        if not tracking and target_p is not None and target_q is not None:
            # Not driving the arms: still show where each target is (the operator may be
            # repositioning), without blends or feed-forward.
            for arm in self._arms.values():
                arm.engage_blend = None
            try:
                targets, _ = self._targets(target_p, target_q, False)
            except Exception:  # display only; the arms are not driven
                targets = {}
        return self._output(
            inputs, joint_states, actual, targets, scale, limited_by, commands, grip, tracking
        )

    def fault_now(self, code: Fault, detail: str) -> None:
        """Latch a fault between steps (a runner that could not send the commands); the next
        step reports it, and it stays until engage or reset: the arms still answering says
        nothing about commands reaching them (a read failure, in contrast, clears once the
        states flow again)."""
        self._on_fault(code, detail)
        self._fault_kept = True

    # ------------------------------------------------------------------ internals
    def _apply(self, inputs: StepInputs) -> None:
        for cmd in inputs.commands:
            if cmd is Command.ENGAGE:
                if not self._estop:  # the runner refuses engage while e-stopped
                    self._engage_request = True
                    self._engaged = True
                    self._fault = None
            elif cmd is Command.DISENGAGE:
                self._engaged = False
                self._engage_request = False
            elif cmd is Command.ESTOP:
                self._estop = True
                self._engaged = False
                self._engage_request = False
                self._fault = (Fault.ESTOP, "")
            elif cmd is Command.RESET:
                self._estop = False
                self._engaged = False
                self._engage_request = False
                self._fault = None
                for arm in self._arms.values():
                    arm.fault = None
        for change in inputs.maps:
            self._set_map(change)
        if inputs.feedforward is not None:
            self._feedforward = bool(inputs.feedforward)
        if inputs.target is not None:
            self._set_target(inputs.target)

    def _set_target(self, target: TargetInput) -> None:
        p = np.asarray(target.position, dtype=float)
        q = np.asarray(target.wxyz, dtype=float)
        stamp = float(target.received_s)
        if self._target_p is None:
            self._target_v_raw = np.zeros(3)
            self._target_w_raw = np.zeros(3)
            self._ref_p, self._ref_q, self._ref_stamp = p, q, stamp
        elif stamp - self._ref_stamp >= 0.5 * self.dt_s:
            # Differences over less than half a tick (a burst of targets after a stall) would
            # turn timing noise into huge velocities: wait for a longer baseline.
            interval = stamp - self._ref_stamp
            v = (p - self._ref_p) / interval
            w = quat_log_wxyz(quat_mul_wxyz(q, quat_conj_wxyz(self._ref_q))) / interval
            # A feed-forward is a hint, never a reason to move fast: bound it.
            cap = 4.0 * self.config.max_speed_mps
            n = norm3(v)
            self._target_v_raw = v if n <= cap else v * (cap / n)
            self._target_w_raw = w
            self._target_interval_s = interval
            self._ref_p, self._ref_q, self._ref_stamp = p, q, stamp
        self._target_p, self._target_q = p, q
        self._target_t = self._t
        self._target_seq = int(target.seq)
        self._target_stamp_s = float(target.stamp_s)
        self._target_received_s = stamp
        self._target_source = target.source
        self._target_wall_s = float(target.received_wall_s)

    def _set_map(self, change: MapInput) -> None:
        arm = self._arms.get(change.robot)
        if arm is None or arm.role != "follower":
            return  # the runner checks; another controller's arm is not ours
        if self._engaged and self.config.blend_s > 0 and (change.map is not arm.map):
            # A switch during a blend restarts from the map being blended to (a small step of
            # at most the remaining blend; the speed limiter bounds it).
            arm.map_blend = _Blend(
                t0_s=self._t,
                duration_s=self.config.blend_s,
                old_map=arm.map,
                old_map_id=arm.map_id,
            )
        else:
            arm.map_blend = None
        arm.map = change.map
        arm.map_id = change.map_id

    def _zeros(self) -> dict[str, np.ndarray]:
        return {r: np.zeros(6) for r in self._arms}

    def _on_fault(self, code: Fault, detail: str) -> None:
        self._fault_kept = False
        if not self._estop:  # a latched e-stop stays the headline
            self._fault = (code, detail)
        self._engaged = False
        self._engage_request = False
        for arm in self._arms.values():
            arm.last_cmd = np.zeros(6)

    def _targets(
        self, p: np.ndarray, q: np.ndarray, feedforward: bool
    ) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Each arm's target and feed-forward velocity, in its workspace frame."""
        t = self._t
        v, w = self._v_ff, self._w_ff
        parts = self._parts
        targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        ff: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for robot, arm in self._arms.items():
            arm.fault = None
            if arm.role == "primary":
                tp, tq, tv = p, q, v
            else:
                t0 = time.perf_counter()
                tp, tq, J = apply_map(arm.map, p, q)
                tv = J @ v
                blend = arm.map_blend
                if blend is not None:
                    wgt, rate = blend.weight(t)
                    if wgt >= 1.0:
                        arm.map_blend = None
                    else:
                        op, oq, oJ = apply_map(blend.old_map, p, q)
                        tv = (1 - wgt) * (oJ @ v) + wgt * tv + rate * (tp - op)
                        tp = (1 - wgt) * op + wgt * tp
                        tq = slerp_wxyz(oq, tq, wgt)
                parts["maps"] += time.perf_counter() - t0
                why = arm.workspace.violation(tp, tq)
                if why is not None:
                    tp = arm.workspace.clamp(tp, tq)
                    tv = np.zeros(3)
                    arm.fault = f"mapped target clamped: {why}"
            tw = w
            eb = arm.engage_blend
            if eb is not None:
                wgt, rate = eb.weight(t)
                if wgt >= 1.0:
                    arm.engage_blend = None
                else:
                    tv = wgt * tv + rate * (tp - eb.start_p)
                    tw = wgt * w
                    tp = (1 - wgt) * eb.start_p + wgt * tp
                    tq = slerp_wxyz(eb.start_q, tq, wgt)
            targets[robot] = (tp, tq)
            if feedforward:
                ff[robot] = (tv, tw)
        return targets, ff

    def _output(
        self,
        inputs: StepInputs,
        states: Mapping[str, JointState],
        actual: Mapping[str, tuple[np.ndarray, np.ndarray]],
        targets: Mapping[str, tuple[np.ndarray, np.ndarray]],
        scale: float,
        limited_by: str | None,
        commands: Mapping[str, np.ndarray],
        grip: Mapping[str, float],
        tracking: bool = False,
    ) -> StepOutput:
        t0 = time.perf_counter()
        robots: dict[str, RobotSnapshot] = {}
        have_fk = bool(actual)
        for robot, arm in self._arms.items():
            st = states.get(robot)
            target = targets.get(robot)
            act = actual.get(robot)
            speed = 0.0
            commanded = 0.0
            if st is not None and act is not None and have_fk:
                J = self._ik.tcp_linear_jacobian(robot)
                speed = norm3(J @ st.velocities)
                if robot in commands:
                    commanded = norm3(J @ commands[robot])
            err = None
            if target is not None and act is not None:
                err = norm3(target[0] - act[0])
            robots[robot] = RobotSnapshot(
                role=arm.role,
                map_id=arm.map_id,
                target_position=None if target is None else frozen_array(target[0]),
                target_wxyz=None if target is None else frozen_array(target[1]),
                actual_position=None if act is None else frozen_array(act[0]),
                actual_wxyz=None if act is None else frozen_array(act[1]),
                joint_positions=None if st is None or not have_fk else frozen_array(st.positions),
                speed_mps=speed,
                limited=scale < 1.0,
                tracking_error_m=err,
                fault=arm.fault,
                commanded_mps=commanded,
                gripper=float(st.gripper) if st is not None and have_fk else float("nan"),
                map_blend=1.0 if arm.map_blend is None else arm.map_blend.weight(self._t)[0],
                tracking=bool(tracking),
                joint_velocities=None if st is None else frozen_array(st.velocities),
                command_velocities=None if robot not in commands else frozen_array(commands[robot]),
                gripper_command=arm.gripper_last,
            )
        timing = inputs.timing
        fault = self._fault
        snap = LoopSnapshot(
            engaged=self._engaged,
            estop=self._estop,
            fault=None if fault is None else fault[0].message(fault[1]),
            rate_hz=timing.rate_hz,
            tick_p99_ms=timing.tick_p99_ms,
            deadline_misses=timing.deadline_misses,
            stamp_s=timing.stamp_s,
            seq=self._seq + 1,
            robots=robots,
            loop_time_s=self._t,
            speed_scale=scale,
            limited_by=limited_by,
            tick_p50_ms=timing.tick_p50_ms,
            last_tick_ms=timing.last_tick_ms,
            running=timing.running,
            feedforward=self._feedforward,
            fault_code=None if fault is None else fault[0].name,
            target_seq=self._target_seq,
            target_stamp_s=self._target_stamp_s,
            target_received_s=self._target_received_s,
            operator_position=None if self._target_p is None else frozen_array(self._target_p),
            operator_wxyz=None if self._target_q is None else frozen_array(self._target_q),
            operator_source=self._target_source,
            operator_stamp_s=self._target_wall_s,
        )
        self._seq += 1
        self._t += self._dt
        parts = self._parts
        parts["output"] = time.perf_counter() - t0
        return StepOutput(commands=commands, gripper=grip, snapshot=snap, parts_s=parts)


def _make_arm(arm: Any, cfg: LoopConfig) -> _Arm:
    return _Arm(
        name=arm.name,
        role=arm.role,
        T_world_ws=np.array(arm.T_world_workspace),
        T_ws_world=np.linalg.inv(arm.T_world_workspace),
        q_world_ws=mat_to_wxyz(arm.T_world_workspace[:3, :3]),
        q_ws_world=quat_conj_wxyz(mat_to_wxyz(arm.T_world_workspace[:3, :3])),
        workspace=arm_workspace(arm, cfg),
    )


def apply_map(map: Any, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p_hat (3,), q_hat (4,), J (3, 3)) of a map (None: identity)."""
    if map is None:
        return p, q, np.eye(3)
    if hasattr(map, "pose"):
        tp, tq = map.pose(p, q)
    else:
        tp, tq = map.position(p), map.orientation(p, q)
    tp = np.asarray(tp, dtype=float).reshape(3)
    tq = np.asarray(tq, dtype=float).reshape(4)
    J = np.asarray(map.jacobian(p), dtype=float).reshape(3, 3)
    if not (np.isfinite(tp).all() and np.isfinite(tq).all() and np.isfinite(J).all()):
        raise TargetError("map: returned a non-finite pose or Jacobian")
    return tp, tq / norm3(tq), J
