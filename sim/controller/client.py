"""`ControllerClient`: the server's side of the controller link.

It speaks the `ControlLoop` API that the teleop service and the UI already use
(`set_primary_target`, `engage`, `estop`, `set_follower_map`, `snapshot`, ...), but every call
goes over Zenoh to all controllers of the cell at once: targets are published (fire and
forget, with seq and stamp), commands are queries to `controller/*/command` whose replies are
each controller's state after the command took effect. `snapshot()` merges the controllers'
latest states into one `LoopSnapshot` (no shadow state machine: the controllers' is the only
one).

A controller that leaves (its liveliness token goes: a process killed, a link cut) is a
`CONTROLLER_LOST` fault in the snapshot, latched until a reset that finds every arm of the
cell driven again; one whose state stops for `lost_timeout_s` is the same fault while the
silence lasts. The client sends the server heartbeat.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import orjson

from sim.config import DEFAULT_BOX_HI_M, DEFAULT_BOX_LO_M, CellConfig
from sim.controller.keys import Keys, close_session, encode_target
from sim.errors import AdmissionError, SimError, TargetError
from sim.faults import Fault
from sim.loop_config import LoopConfig
from sim.safety import arm_workspace, check_pose
from sim.snapshot import LoopSnapshot, RobotSnapshot, snapshot_from_dict
from sim.thread_priority import raise_heartbeat_priority
from sim.zenoh_session import ZenohConfig

__all__ = ["ClientConfig", "ControllerClient", "ControllerError", "is_newer"]

_ERRORS: dict[str, type[SimError]] = {"TargetError": TargetError, "AdmissionError": AdmissionError}


class ControllerError(SimError):
    """A controller refused a command, or did not answer."""


@dataclass(frozen=True)
class ClientConfig:
    """cell_key: the `<cell>` of the keys. zenoh: the session (listen for child controllers,
    connect to remote ones). heartbeat_period_s: how often the server says it is alive.
    lost_timeout_s: state silence after which a controller counts as lost. command_timeout_s:
    how long a command waits for every controller's reply. workspace_lo_m / hi_m, reach_m:
    the primary's box and reach, checked before a target is sent."""

    cell_key: str = "paper"
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    heartbeat_period_s: float = 0.05
    lost_timeout_s: float = 0.15
    command_timeout_s: float = 1.0
    workspace_lo_m: tuple[float, float, float] = DEFAULT_BOX_LO_M
    workspace_hi_m: tuple[float, float, float] = DEFAULT_BOX_HI_M
    reach_m: float = LoopConfig.reach_m


def is_newer(held: Mapping[str, Any] | None, incoming: Mapping[str, Any]) -> bool:
    """Whether controller state `incoming` replaces `held`: a later tick of the same controller
    process (`instance`), or any state of another process of that id (a restart)."""
    if held is None or held.get("instance") != incoming.get("instance"):
        return True
    try:
        return int(incoming["seq"]) >= int(held["seq"])
    except (KeyError, TypeError, ValueError):
        return True


class _Remote:
    """What the client knows of one controller."""

    def __init__(self, cid: str) -> None:
        self.id = cid
        self.alive = False
        self.state: dict[str, Any] | None = None
        self.snapshot: LoopSnapshot | None = None
        self.received_s = -math.inf


class ControllerClient:
    """Drives every controller of `cell` over Zenoh (see the module docstring)."""

    answers_after_effect = True
    """Commands return once every controller applied them (no polling for the state)."""

    def __init__(self, cell: CellConfig, config: ClientConfig | None = None) -> None:
        self.cell = cell
        self.config = cfg = config or ClientConfig()
        self.keys = Keys(cfg.cell_key)
        self.id = uuid.uuid4().hex[:12]
        self._workspace = arm_workspace(cell.primary, cfg)  # as the controller checks it
        self._lock = threading.Lock()
        self._remotes: dict[str, _Remote] = {}
        self._lost: str | None = None  # latched CONTROLLER_LOST detail
        self._seq = 0
        self._session: Any = None
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._heartbeat: threading.Thread | None = None
        self._target_pub: Any = None
        self._on_up: list[Callable[[str], None]] = []
        self._listeners: list[Callable[[LoopSnapshot], None]] = []
        self._sources: dict[int, str] = {}  # seq -> source of the latest targets sent
        self._fast_sub: Any = None  # the loop-rate state, declared while someone listens
        self._fast_latest: dict[str, LoopSnapshot] = {}  # per controller, while listened to
        self.running = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ControllerClient:
        k = self.keys
        self._session = s = _open_session(self.config.zenoh, k)
        try:
            import zenoh

            self._target_pub = s.declare_publisher(
                k.target, congestion_control=zenoh.CongestionControl.DROP, express=True
            )
            self._declared += [
                self._target_pub,
                s.declare_subscriber(k.state_slow(), self._on_state),
                s.liveliness().declare_subscriber(
                    k.alive_controller(), self._on_alive, history=True
                ),
                s.liveliness().declare_token(k.alive_server(self.id)),
            ]
        except BaseException:
            self.close()
            raise
        self._heartbeat = threading.Thread(target=self._beat, name="replica-heartbeat", daemon=True)
        self._heartbeat.start()
        self.running = True
        return self

    def close(self) -> None:
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join(1.0)
            self._heartbeat = None
        with self._lock:
            fast, self._fast_sub = self._fast_sub, None
        close_session(self._session, self._declared + ([fast] if fast is not None else []))
        self._session = None
        self.running = False

    stop = close

    def on_controller_up(self, callback: Callable[[str], None]) -> None:
        """Call `callback(controller_id)` when a controller (re)appears (from Zenoh's thread:
        hand heavy work to another thread)."""
        self._on_up.append(callback)

    def wait_for_arms(self, timeout_s: float) -> bool:
        """Wait until every arm of the cell is driven by a live controller with a state."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self._uncovered():
                return True
            time.sleep(0.01)
        return not self._uncovered()

    # ------------------------------------------------------------------ ControlLoop API
    @property
    def loop(self) -> ControllerClient:
        return self

    def set_primary_target(
        self,
        position: Any,
        wxyz: Any,
        *,
        seq: int | None = None,
        stamp_s: float | None = None,
        source: str | None = None,
    ) -> int:
        """Check and publish a primary target; returns its seq. Raises TargetError naming
        the problem (not sent). `source` stays here (the 72-byte payload does not carry it):
        the listeners' snapshots get it back by the seq the controller acted on."""
        p, q = check_pose(position, wxyz)
        why = self._workspace.violation(p, q)
        if why is not None:
            raise TargetError(f"target: {self.cell.primary.name} {why}")
        with self._lock:
            self._seq = self._seq + 1 if seq is None else int(seq)
            n = self._seq
            if source is not None:
                self._sources[n] = source
                while len(self._sources) > 256:
                    del self._sources[next(iter(self._sources))]
        stamp = time.time() if stamp_s is None or not math.isfinite(stamp_s) else stamp_s
        self._target_pub.put(encode_target(n, stamp, p, q))
        return n

    def engage(self) -> LoopSnapshot:
        snap = self.snapshot()
        if snap.estop:
            raise ControllerError("engage: the e-stop is latched; reset() first")
        if self._lost is not None:
            raise ControllerError(Fault.CONTROLLER_LOST.message(self._lost))
        return self.command("engage")

    def disengage(self) -> LoopSnapshot:
        return self.command("disengage", strict=False)

    def estop(self) -> LoopSnapshot:
        return self.command("estop", strict=False)

    def reset(self) -> LoopSnapshot:
        missing = self._uncovered()
        if missing:
            raise ControllerError(
                Fault.CONTROLLER_LOST.message(f"no controller drives {', '.join(missing)}")
            )
        snap = self.command("reset")
        with self._lock:
            self._lost = None
        return self.snapshot() if snap is None else snap

    def set_follower_map(
        self, robot: str, map: Any, *, map_id: Any = None, force: bool = False
    ) -> LoopSnapshot:
        params = None if map is None else map.to_dict()
        # The controller checks the map over the box again (seconds for a fine grid).
        return self.command(
            "map", robot=robot, map=params, map_id=map_id, force=bool(force), timeout_s=30.0
        )

    def set_gripper(self, robot: str, closure: float) -> LoopSnapshot:
        return self.command("gripper", robot=robot, closure=float(closure))

    def set_feedforward(self, enabled: bool) -> LoopSnapshot:
        return self.command("feedforward", enabled=bool(enabled))

    def yield_to_ticks(self, clear_s: float = 0.0, timeout_s: float = 0.0) -> None:
        """Nothing to yield to: the loop runs in another process."""

    def add_listener(self, callback: Any) -> None:
        """Call `callback(snapshot)` at the loop rate of the controller that drives the primary,
        with every arm of the cell (the others' latest states; a recorder is such a listener).
        Runs on Zenoh's thread: keep it short."""
        with self._lock:
            self._listeners.append(callback)
            if self._fast_sub is None and self._session is not None:
                self._fast_sub = self._session.declare_subscriber(
                    self.keys.state(), self._on_fast_state
                )

    def remove_listener(self, callback: Any) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)
            sub, idle = self._fast_sub, not self._listeners
            if idle:
                self._fast_sub = None
                self._fast_latest.clear()
        if idle and sub is not None:
            with contextlib.suppress(Exception):
                sub.undeclare()

    def _on_fast_state(self, sample: Any) -> None:
        try:
            snap = snapshot_from_dict(orjson.loads(sample.payload.to_bytes()))
        except (ValueError, KeyError, TypeError):
            return
        cid = self.keys.controller_of(str(sample.key_expr)) or "?"
        primary = self.cell.primary.name
        with self._lock:
            listeners = list(self._listeners)
            source = self._sources.get(snap.target_seq)
            # Several controllers: one frame per tick of the primary's controller, with every
            # other arm's latest state (at most one of its ticks old), so a listener sees the
            # whole cell at one rate and one seq (the primary's controller's).
            self._fast_latest[cid] = snap
            if primary not in snap.robots:
                return
            if len(self._fast_latest) > 1:
                robots = {}
                for other in self._fast_latest.values():
                    robots.update(other.robots)
                robots.update(snap.robots)
                snap = dataclasses.replace(
                    snap, robots={a: robots[a] for a in self.cell.names if a in robots}
                )
        if snap.operator_source is None and source is not None:
            snap = dataclasses.replace(snap, operator_source=source)
        for callback in listeners:
            try:
                callback(snap)
            except Exception:
                self.remove_listener(callback)

    # ------------------------------------------------------------------ commands
    def command(
        self, op: str, *, strict: bool = True, timeout_s: float | None = None, **args: Any
    ) -> LoopSnapshot:
        """Send `op` to every controller; returns the merged state after it took effect.
        Raises the controller's error (TargetError, AdmissionError, ControllerError) when one
        refuses; with `strict`, also when a controller that should answer did not."""
        if self._session is None:
            raise ControllerError("controller link is closed")
        payload = json.dumps({"op": op, **args})
        expected = self._alive_ids()
        replies: dict[str, dict[str, Any]] = {}
        errors: list[tuple[str, str, str]] = []
        timeout_s = self.config.command_timeout_s if timeout_s is None else timeout_s
        for reply in self._session.get(self.keys.command(), payload=payload, timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            try:
                msg = orjson.loads(ok.payload.to_bytes())
            except ValueError:
                continue
            cid = self.keys.controller_of(str(ok.key_expr)) or "?"
            if msg.get("ok"):
                replies[cid] = msg
                self._store(cid, msg)
            else:
                errors.append((cid, str(msg.get("kind")), str(msg.get("error"))))
        if errors:
            cid, kind, text = errors[0]
            raise _ERRORS.get(kind, ControllerError)(text)
        missing = sorted(expected - set(replies))
        if strict and (missing or not replies):
            who = ", ".join(missing) + " did" if missing else "no controller did"
            raise ControllerError(f"{op}: {who} not answer within {timeout_s} s")
        return self.snapshot()

    # ------------------------------------------------------------------ state
    def snapshot(self) -> LoopSnapshot:
        """The cell's state: every live controller's latest, merged (see module docstring)."""
        now = time.monotonic()
        silent = None
        with self._lock:
            remotes = [r for r in self._remotes.values() if r.snapshot is not None]
            for r in self._remotes.values():
                age = now - r.received_s
                if r.alive and r.snapshot is not None and age > self.config.lost_timeout_s:
                    # Shown while it lasts; only the liveliness token leaving latches (a busy
                    # machine may hold a live controller's state back for a moment).
                    silent = silent or f"controller '{r.id}' sent no state for {age:.3f} s"
            lost = self._lost or silent
        robots: dict[str, RobotSnapshot] = {}
        snaps = [r.snapshot for r in remotes if r.alive and r.snapshot is not None]
        for s in snaps:
            robots.update(s.robots)
        uncovered = [a for a in self.cell.names if a not in robots]
        fault = code = None
        for s in snaps:
            if s.fault is not None and (fault is None or s.estop):
                fault, code = s.fault, s.fault_code
        if lost is not None and fault is None:
            fault, code = Fault.CONTROLLER_LOST.message(lost), Fault.CONTROLLER_LOST.name
        elif uncovered and fault is None:
            detail = f"no controller drives {', '.join(uncovered)}"
            fault, code = Fault.CONTROLLER_LOST.message(detail), Fault.CONTROLLER_LOST.name
        engaged = bool(snaps) and all(s.engaged for s in snaps) and lost is None
        first = snaps[0] if snaps else None
        return LoopSnapshot(
            engaged=engaged,
            estop=any(s.estop for s in snaps),
            fault=fault,
            rate_hz=min((s.rate_hz for s in snaps), default=0.0),
            tick_p99_ms=max((s.tick_p99_ms for s in snaps), default=0.0),
            deadline_misses=sum(s.deadline_misses for s in snaps),
            stamp_s=max((s.stamp_s for s in snaps), default=0.0),
            seq=min((s.seq for s in snaps), default=0),
            robots={a: robots[a] for a in self.cell.names if a in robots},
            loop_time_s=0.0 if first is None else first.loop_time_s,
            speed_scale=min((s.speed_scale for s in snaps), default=1.0),
            limited_by=next((s.limited_by for s in snaps if s.limited_by), None),
            tick_p50_ms=max((s.tick_p50_ms for s in snaps), default=0.0),
            last_tick_ms=max((s.last_tick_ms for s in snaps), default=0.0),
            running=bool(snaps) and all(s.running for s in snaps),
            feedforward=all(s.feedforward for s in snaps),
            fault_code=code,
            target_seq=min((s.target_seq for s in snaps), default=-1),
        )

    def states(self) -> dict[str, dict[str, Any]]:
        """Each live controller's latest raw state payload (latencies, e-stop times)."""
        with self._lock:
            return {r.id: dict(r.state) for r in self._remotes.values() if r.state and r.alive}

    def controllers(self) -> dict[str, bool]:
        with self._lock:
            return {r.id: r.alive for r in self._remotes.values()}

    # ------------------------------------------------------------------ internals
    def _beat(self) -> None:
        raise_heartbeat_priority()  # the controllers stop the arms after 0.2 s without one
        key = self.keys.heartbeat
        period = self.config.heartbeat_period_s
        while not self._stop.wait(period):
            with contextlib.suppress(Exception):
                self._session.put(key, self.id)

    def _on_state(self, sample: Any) -> None:
        cid = self.keys.controller_of(str(sample.key_expr))
        if cid is None:
            return
        with contextlib.suppress(ValueError, KeyError, TypeError):
            self._store(cid, orjson.loads(sample.payload.to_bytes()))

    def _store(self, cid: str, msg: Mapping[str, Any]) -> None:
        snap = snapshot_from_dict(msg)
        with self._lock:
            r = self._remotes.setdefault(cid, _Remote(cid))
            if not is_newer(r.state, msg):
                # A decimated state sent before a command's reply can reach Zenoh's callback
                # thread after the reply: taken, it would undo the command (a reset shown as
                # still e-stopped).
                return
            r.state, r.snapshot, r.received_s = dict(msg), snap, time.monotonic()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        cid = str(sample.key_expr).rsplit("/", 1)[-1]
        up = sample.kind != zenoh.SampleKind.DELETE
        with self._lock:
            r = self._remotes.setdefault(cid, _Remote(cid))
            r.alive = up
            if up:
                r.received_s = time.monotonic()
            else:
                self._lose(cid, f"controller '{cid}' left")
        if up:
            for callback in list(self._on_up):
                with contextlib.suppress(Exception):
                    callback(cid)

    def _lose(self, cid: str, detail: str) -> None:
        if self._lost is None:
            self._lost = detail

    def _alive_ids(self) -> set[str]:
        with self._lock:
            return {r.id for r in self._remotes.values() if r.alive}

    def _uncovered(self) -> list[str]:
        with self._lock:
            driven: set[str] = set()
            for r in self._remotes.values():
                if r.alive and r.state is not None:
                    driven.update(r.state.get("arms") or ())
        return [a for a in self.cell.names if a not in driven]


def _open_session(config: ZenohConfig, keys: Keys) -> Any:
    """The server's session, whose router forwards the loop-rate state key with congestion
    control DROP. The controllers send it with BLOCK (lossless to this session's own
    listeners); forwarded with BLOCK, a stalled client of the router (another recorder, a
    debugger stopped at a breakpoint) would make the router wait on that client's link and
    hold back everything the controllers send here, replies and the decimated state among
    them (measured: a 3 s stall delayed replies by 2.4 s). Such a client loses ticks
    instead, and sees the gaps in `seq`."""
    import zenoh

    from sim.errors import BackendError
    from sim.zenoh_session import session_config

    zc = session_config(config)
    try:
        rules = json.loads(zc.get_json("qos/network"))
    except Exception:
        rules = []
    rules = [
        *(rules if isinstance(rules, list) else []),
        {
            "id": "replica-state-forwarded-drop",
            "messages": ["put"],
            "flows": ["egress"],
            "key_exprs": [keys.state()],
            "overwrite": {"congestion_control": "drop"},
        },
    ]
    try:
        zc.insert_json5("qos/network", json.dumps(rules))
        return zenoh.open(zc)
    except Exception as exc:
        raise BackendError(f"zenoh: cannot open a {config.mode} session: {exc}") from None
