"""The teleoperation state machine: clutch (engage/disengage), e-stop, reset, the primary
target and which map drives which follower (with the map admission rule).

    disengaged --engage--> engaged --disengage--> disengaged
        any --estop--> estopped --reset--> disengaged   (engage refused while estopped)

With a controller attached (`sim.controller.ControllerClient`, or an in-process
`sim.ControlLoop`) this service is a thin client: it checks the request, persists map
assignments, and forwards; the state machine is the controller's alone and every state it
returns is the controller's (a command's answer is the state after it took effect). Without
one (`--no-loop`: `loop: None` in the state) it keeps a small state machine of its own so the
API can be tried, and a follower's target is then the primary target through its map.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.errors import ConflictError, InvalidInputError, NotFoundError, ServerError
from server.records import LoopStats, Pose, RobotState, TeleopState
from server.services.maps import MapService
from server.services.workspaces import WorkspaceService
from server.store import Store
from server.validation import check_name, check_position, check_wxyz
from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M

log = logging.getLogger(__name__)
IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TeleopConfig:
    """primary_robot: the robot the operator drives when no cell says otherwise.
    box_lo_m/box_hi_m (3,): the workspace box a primary target must lie in [m].
    max_gradient: admission limit on a map's largest Jacobian norm over the box."""

    primary_robot: str = "left_arm"
    box_lo_m: tuple[float, float, float] = DEFAULT_BOX_LO_M
    box_hi_m: tuple[float, float, float] = DEFAULT_BOX_HI_M
    max_gradient: float = 50.0


class TeleopService:
    """Owns the teleop state machine; forwards to `loop` (a `sim.ControlLoop`) when attached."""

    def __init__(
        self,
        store: Store,
        workspaces: WorkspaceService,
        maps: MapService,
        config: TeleopConfig | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._store = store
        self._workspaces = workspaces
        self._maps = maps
        self.config = config or TeleopConfig()
        self._clock = clock
        self._lock = threading.RLock()
        self._engaged = False
        self._estop = False
        self._fault: str | None = None
        self._target: Pose | None = None
        self._seq = 0
        self._loop: Any = None
        self._roles: dict[str, str] | None = None  # from the cell, when a loop runs

    # loop wiring -------------------------------------------------------------------------
    @property
    def loop(self) -> Any:
        return self._loop

    def attach_loop(self, loop: Any, roles: Mapping[str, str], *, push_maps: bool = True) -> None:
        """Drive `loop` from now on; `roles`: robot -> "primary" | "follower" (the cell's).
        Persisted follower maps are handed to the loop (refused ones are logged)."""
        with self._lock:
            self._loop = loop
            self._roles = dict(roles)
        if push_maps:
            self.push_maps()

    def detach_loop(self) -> None:
        with self._lock:
            self._loop = None
            self._roles = None

    # reads -------------------------------------------------------------------------------
    def roles(self) -> dict[str, str]:
        """robot -> "primary" | "follower"."""
        if self._roles is not None:
            return dict(self._roles)
        robots = set(self._workspace_robots()) | set(self.assignments())
        primary = self.config.primary_robot
        roles = {r: "follower" for r in sorted(robots) if r != primary}
        return {primary: "primary", **roles}

    def primary_robot(self) -> str:
        return next(r for r, role in self.roles().items() if role == "primary")

    def assignments(self) -> dict[str, int]:
        """follower robot -> map id, as persisted."""
        with self._store.read() as conn:
            rows = conn.execute("SELECT robot, map_id FROM assignments ORDER BY robot")
            return {r["robot"]: int(r["map_id"]) for r in rows}

    def state(self) -> TeleopState:
        loop = self._loop
        if loop is not None:
            # Lock-free: the loop's snapshot is immutable, and the stream must never wait
            # behind a command that is settling.
            return self._loop_state(loop.snapshot())
        with self._lock:
            self._seq += 1
            return self._own_state()

    # commands ----------------------------------------------------------------------------
    def set_primary_target(
        self,
        position: Any,
        wxyz: Any = None,
        *,
        seq: int | None = None,
        stamp_s: float | None = None,
        source: str = "api",
    ) -> Pose:
        """Where the primary gripper should be, in the primary workspace frame. seq, stamp_s:
        the sender's sequence number and `time.time()` stamp (latency is measured from it);
        source: who sends it ("api", "ui", ...), recorded with the target."""
        pos = check_position(position, "position")
        quat = IDENTITY_WXYZ if wxyz is None else check_wxyz(wxyz, "wxyz")
        lo, hi = np.asarray(self.config.box_lo_m), np.asarray(self.config.box_hi_m)
        if np.any(np.asarray(pos) < lo) or np.any(np.asarray(pos) > hi):
            raise InvalidInputError(
                f"position: {[float(v) for v in pos]} is outside the workspace box "
                f"{lo.tolist()} .. {hi.tolist()} m",
                field="position",
                code="outside_workspace",
            )
        target = Pose(position=pos, wxyz=quat)
        loop = self._loop
        if loop is not None:
            # No lock: a target must never wait behind a command that is being answered.
            if self._is_estopped():
                raise ConflictError(
                    "e-stop is active: reset before sending targets", code="estop_active"
                )
            self._forward(
                loop.set_primary_target,
                np.asarray(pos),
                np.asarray(quat),
                seq=seq,
                stamp_s=float("nan") if stamp_s is None else float(stamp_s),
                source=source,
            )
            self._target = target  # what this server last sent (for the UI's gizmo)
            return target
        with self._lock:
            if self._estop:
                raise ConflictError(
                    "e-stop is active: reset before sending targets", code="estop_active"
                )
            self._target = target
            return target

    def engage(self) -> TeleopState:
        if self._is_estopped():
            raise ConflictError("e-stop is active: reset before engaging", code="estop_active")
        fault = self._current_fault()
        if fault is not None:
            raise ConflictError(f"fault: {fault}; reset before engaging", code="fault")
        return self._command("engage", lambda snap: snap.engaged or snap.fault is not None)

    def disengage(self) -> TeleopState:
        return self._command("disengage", lambda snap: not snap.engaged)

    def estop(self) -> TeleopState:
        return self._command("estop", lambda snap: snap.estop)

    def reset(self) -> TeleopState:
        """Clear the e-stop and any fault; the clutch stays disengaged."""
        return self._command("reset", lambda snap: not snap.estop)

    def set_gripper(self, robot: str, closure: Any) -> TeleopState:
        """Gripper of `robot`: closure in [0, 1] (0 open, 1 closed)."""
        check_name(robot, "robot")
        if robot not in self.roles():
            raise NotFoundError(f"robot '{robot}' is not part of the cell", field="robot")
        if isinstance(closure, bool) or not isinstance(closure, int | float):
            raise InvalidInputError("closure: must be a number in [0, 1]", field="closure")
        if not 0.0 <= float(closure) <= 1.0:
            raise InvalidInputError(f"closure: {closure} is outside [0, 1]", field="closure")
        loop = self._loop
        if loop is None:
            raise ConflictError("gripper: no control loop runs (start with --loop)", code="no_loop")
        if self._is_estopped():
            raise ConflictError(
                "e-stop is active: reset before moving grippers", code="estop_active"
            )
        self._forward(loop.set_gripper, robot, float(closure))
        return self.state()

    def push_maps(self) -> None:
        """Hand the persisted follower maps to the controllers (after one (re)started)."""
        loop, roles = self._loop, self._roles
        if loop is None or roles is None:
            return
        for robot, map_id in self.assignments().items():
            if roles.get(robot) != "follower":
                log.warning("map %s is assigned to '%s', not a follower of the cell", map_id, robot)
                continue
            try:
                loop.set_follower_map(robot, self._maps.get_map(map_id), map_id=map_id)
            except Exception as exc:  # a map the loop refuses must not stop the server
                log.warning("loop refused map %s for '%s': %s", map_id, robot, exc)

    def push_maps_soon(self) -> None:
        """`push_maps` on a thread of its own (callable from Zenoh's callback thread)."""
        threading.Thread(target=self.push_maps, name="replica-push-maps", daemon=True).start()

    def _command(self, op: str, done: Callable[[Any], bool]) -> TeleopState:
        loop = self._loop
        if loop is not None:
            self._forward(getattr(loop, op))
            if not getattr(loop, "answers_after_effect", False):
                self._settle(done)  # an in-process loop applies commands on its next tick
            return self.state()
        with self._lock:
            if op == "engage":
                self._engaged = True
            elif op == "disengage":
                self._engaged = False
            elif op == "estop":
                self._estop, self._engaged = True, False
            else:
                self._estop, self._fault, self._engaged = False, None, False
            return self.state()

    def assign_map(self, robot: str, map_id: int | None, *, force: bool = False) -> TeleopState:
        """Let map `map_id` drive follower `robot` (None: unassign; the loop then uses the
        identity map).

        Admission: the map must exist (404), link the primary robot's workspace to one of
        `robot`'s (409 `map_wrong_robot`), be fresh (409 `map_stale`), not fold (409
        `map_not_admissible`) and keep its max gradient within the limit (409 unless `force`).
        """
        check_name(robot, "robot")
        roles = self.roles()
        if robot not in roles and (self._roles is not None or not self._is_workspace_robot(robot)):
            raise NotFoundError(f"robot '{robot}' is not part of the cell", field="robot")
        if roles.get(robot) == "primary":
            # 409 like an unknown robot's 404: the cell's roles are state, not the request's.
            raise ConflictError(
                f"robot: '{robot}' is the primary; maps drive followers",
                field="robot",
                code="not_a_follower",
            )
        with self._lock:
            fitted = None
            if map_id is not None:
                fitted = self._admit(robot, map_id, force=force)
            loop = self._loop
            if loop is not None:
                self._forward(loop.set_follower_map, robot, fitted, map_id=map_id, force=force)
                if not getattr(loop, "answers_after_effect", False):
                    self._settle(lambda snap: _map_id_of(snap, robot) == map_id)
            now = self._clock()
            with self._store.transaction() as conn:
                if map_id is None:
                    conn.execute("DELETE FROM assignments WHERE robot = ?", (robot,))
                else:
                    if (
                        conn.execute("SELECT 1 FROM maps WHERE id = ?", (map_id,)).fetchone()
                        is None
                    ):
                        raise NotFoundError(f"map {map_id} does not exist", field="map_id")
                    conn.execute(
                        "INSERT INTO assignments (robot, map_id, updated_at) VALUES (?, ?, ?)"
                        " ON CONFLICT(robot) DO UPDATE SET map_id = excluded.map_id,"
                        " updated_at = excluded.updated_at",
                        (robot, map_id, now),
                    )
            return self.state()

    # internals ---------------------------------------------------------------------------
    def _is_workspace_robot(self, robot: str) -> bool:
        return robot in self._workspace_robots()

    def _workspace_robots(self) -> list[str]:
        with self._store.read() as conn:
            return [r[0] for r in conn.execute("SELECT DISTINCT robot FROM workspaces")]

    def _admit(self, robot: str, map_id: int, *, force: bool) -> Any:
        record = self._maps.get(map_id)
        try:
            fw = self._workspaces.get(record.follower)
            pw = self._workspaces.get(record.primary)
        except NotFoundError:
            raise ConflictError(
                f"map {map_id}: its workspaces no longer exist", field="map_id", code="map_stale"
            ) from None
        # Which robots a stored map's workspaces belong to is state (409, like map_stale).
        if fw.robot != robot:
            raise ConflictError(
                f"map_id: map {map_id} maps into workspace '{fw.name}' of robot '{fw.robot}', "
                f"not of '{robot}'",
                field="map_id",
                code="map_wrong_robot",
            )
        primary = self.primary_robot()
        if pw.robot != primary:
            raise ConflictError(
                f"map_id: map {map_id} starts from workspace '{pw.name}' of robot '{pw.robot}', "
                f"not of the primary '{primary}'",
                field="map_id",
                code="map_wrong_robot",
            )
        if record.stale:
            raise ConflictError(
                f"map {map_id} is stale (keypoints changed since the fit): refit it first",
                field="map_id",
                code="map_stale",
            )
        q = record.quality
        min_det = q.get("min_det")
        if (
            q.get("folds")
            or (min_det is not None and min_det <= 0)
            or q.get("max_gradient") is None
        ):
            raise ConflictError(
                f"map {map_id} folds (min det J = {min_det}) and is no diffeomorphism: "
                "it can never drive a follower",
                field="map_id",
                code="map_not_admissible",
            )
        grad = float(q["max_gradient"])
        if grad > self.config.max_gradient and not force:
            raise ConflictError(
                f"map {map_id} has max gradient {grad:.3g} > the limit "
                f"{self.config.max_gradient:g} (control.max_gradient): the follower would move "
                "too fast; pass force=true to accept it anyway",
                field="map_id",
                code="map_not_admissible",
            )
        return self._maps.get_map(map_id)

    def _forward(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        from sim.errors import SimError

        try:
            return fn(*args, **kwargs)
        except SimError as exc:
            name = type(exc).__name__
            if name == "TargetError":
                raise InvalidInputError(str(exc), field="position", code="invalid_target") from None
            if name == "AdmissionError":
                raise ConflictError(str(exc), field="map_id", code="map_not_admissible") from None
            raise ConflictError(f"control loop: {exc}", code="loop_refused") from None
        except (ValueError, ServerError) as exc:
            raise InvalidInputError(str(exc)) from None

    def _settle(self, done: Callable[[Any], bool], timeout_s: float = 0.25) -> None:
        """Wait (briefly) until the loop's snapshot shows a command took effect, so the state
        a command returns is the state after it; the loop applies commands on its next tick."""
        deadline = time.monotonic() + timeout_s
        while not done(self._loop.snapshot()) and time.monotonic() < deadline:
            time.sleep(0.002)

    def _is_estopped(self) -> bool:
        if self._loop is not None:
            return bool(self._loop.snapshot().estop)
        return self._estop

    def _current_fault(self) -> str | None:
        if self._loop is not None:
            return self._loop.snapshot().fault
        return self._fault

    def _own_state(self) -> TeleopState:
        assigned = self.assignments()
        robots: dict[str, RobotState] = {}
        for robot, role in self.roles().items():
            map_id = assigned.get(robot) if role == "follower" else None
            target = self._target if role == "primary" else self._follower_target(map_id)
            robots[robot] = RobotState(
                role=role,
                map_id=map_id,
                target=target,
                actual=None,
                joint_positions=None,
                speed_mps=None,
                limited=False,
            )
        return TeleopState(
            engaged=self._engaged,
            estop=self._estop,
            fault=self._fault,
            loop=None,
            robots=robots,
            primary_target=self._target,
            stamp_s=self._clock(),
            seq=self._seq,
        )

    def _follower_target(self, map_id: int | None) -> Pose | None:
        if map_id is None or self._target is None:
            return None
        try:
            m = self._maps.get_map(map_id)
            p = np.asarray(self._target.position)
            pos = m.position(p)
            quat = m.orientation(p, np.asarray(self._target.wxyz))
        except Exception as exc:  # a broken map shows as no target, never as a crash
            log.warning("map %s cannot map the primary target: %s", map_id, exc)
            return None
        return Pose(position=_tuple(pos), wxyz=_tuple(quat))

    def _loop_state(self, snap: Any) -> TeleopState:
        robots: dict[str, RobotState] = {}
        for robot, rs in snap.robots.items():
            robots[robot] = RobotState(
                role=rs.role,
                map_id=rs.map_id,
                target=_pose(rs.target_position, rs.target_wxyz),
                actual=_pose(rs.actual_position, rs.actual_wxyz),
                joint_positions=None
                if rs.joint_positions is None
                else tuple(float(v) for v in rs.joint_positions),
                speed_mps=None if rs.speed_mps is None else float(rs.speed_mps),
                limited=bool(rs.limited),
                fault=getattr(rs, "fault", None),
            )
        return TeleopState(
            engaged=bool(snap.engaged),
            estop=bool(snap.estop),
            fault=snap.fault,
            loop=LoopStats(
                rate_hz=float(snap.rate_hz),
                tick_p99_ms=float(snap.tick_p99_ms),
                deadline_misses=int(snap.deadline_misses),
            ),
            robots=robots,
            primary_target=self._target,
            stamp_s=self._clock(),
            seq=int(getattr(snap, "seq", self._seq)),
        )


def _map_id_of(snap: Any, robot: str) -> Any:
    rs = snap.robots.get(robot)
    return None if rs is None else rs.map_id


def _tuple(arr: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(arr, dtype=float).ravel())


def _pose(position: Any, wxyz: Any) -> Pose | None:
    if position is None:
        return None
    return Pose(position=_tuple(position), wxyz=None if wxyz is None else _tuple(wxyz))
