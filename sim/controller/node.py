"""`ControllerNode`: a `ControlLoop` whose inputs and outputs are Zenoh keys.

It subscribes to the cell's primary target and the server heartbeat, answers commands (each
reply is the state after the command took effect: sent once the first tick that applied it
has run), publishes its state every tick (only while someone subscribes) and decimated, and
holds a liveliness token. No web request shares its process, so none can delay a tick; the
loop's thread only decides what goes out after a tick, and two publisher threads encode and
send it (`_Outbox`: replies and the decimated key on one, the lossless every-tick key on the
other), so a recorder subscribing to every tick costs the tick nothing.

Safety across the process boundary:
- e-stop: the command's callback sends zero velocity to every arm at once (Zenoh's thread),
  before the tick that latches it;
- server heartbeat: while engaged, `server_timeout_s` without a heartbeat stops every arm, and
  so does the last server's liveliness token leaving (a killed server, engaged or not): fault
  `SERVER_SILENT`, latched until a reset, so a restarted server finds the controller
  disengaged with the reason shown.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from sim.controller.keys import Keys, check_key_name, close_session, decode_target
from sim.errors import SimError
from sim.faults import Fault
from sim.snapshot import LoopSnapshot, snapshot_to_dict
from sim.thread_priority import raise_thread_priority
from sim.zenoh_session import ZenohConfig, open_session

__all__ = ["ControllerNode", "NodeConfig"]
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeConfig:
    """cell_key: the `<cell>` of the keys. controller_id: this controller's name in them.
    zenoh: the link to the server (listen / connect endpoints). server_timeout_s: heartbeat
    silence that stops the arms. state_rate_hz: rate of the decimated state key.
    latency_window: targets over which the latency percentiles are taken."""

    cell_key: str = "paper"
    controller_id: str = "c0"
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    server_timeout_s: float = 0.2
    state_rate_hz: float = 50.0
    latency_window: int = 2000

    def __post_init__(self) -> None:
        check_key_name(self.controller_id, "controller id")
        check_key_name(self.cell_key, "cell key")
        for name in ("server_timeout_s", "state_rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise SimError(f"controller: {name} must be a positive number, got {v!r}")


class _Latency:
    """Per new target acted on: its age at command time and the time from its arrival."""

    def __init__(self, window: int) -> None:
        self.age_ms: deque[float] = deque(maxlen=window)
        self.arrival_ms: deque[float] = deque(maxlen=window)
        self.last_seq = -1
        self.last_age_ms = math.nan
        self.last_arrival_ms = math.nan
        self.count = 0
        self._pct: dict[str, float | None] = {}

    def record(self, snap: LoopSnapshot) -> None:
        """Note the tick's target if it is a new one (its commands were sent just before the
        listeners run)."""
        if snap.target_seq == self.last_seq or snap.target_seq < 0:
            return
        self.last_seq = snap.target_seq
        self.last_arrival_ms = (time.perf_counter() - snap.target_received_s) * 1e3
        self.last_age_ms = (time.time() - snap.target_stamp_s) * 1e3
        self.count += 1
        self.arrival_ms.append(self.last_arrival_ms)
        if not math.isnan(self.last_age_ms):
            self.age_ms.append(self.last_age_ms)

    def summary(self, refresh: bool) -> dict[str, Any]:
        """The latest values, and percentiles (recomputed only when `refresh`: they cost
        ~0.1 ms, too much for every tick)."""

        def pct(values: deque[float], q: float) -> float | None:
            return float(np.percentile(np.fromiter(values, float), q)) if values else None

        if refresh or not self._pct:
            self._pct = {
                "target_age_ms_p50": pct(self.age_ms, 50),
                "target_age_ms_p99": pct(self.age_ms, 99),
                "arrival_to_command_ms_p50": pct(self.arrival_ms, 50),
                "arrival_to_command_ms_p99": pct(self.arrival_ms, 99),
            }
        return {
            "target_seq": self.last_seq,
            "target_age_ms": None if math.isnan(self.last_age_ms) else self.last_age_ms,
            "arrival_to_command_ms": None
            if math.isnan(self.last_arrival_ms)
            else self.last_arrival_ms,
            "targets": self.count,
            **self._pct,
        }


@dataclass
class _Job:
    """What goes out after one tick: its snapshot, the extras of the payload, the commands
    to answer, and whether the loop-rate and decimated keys get it."""

    snap: LoopSnapshot
    extras: dict[str, Any]
    replies: list[Any]
    full: bool
    slow: bool


OUTBOX_DEPTH = 1000
"""Loop-rate states the outbox holds while their put waits (2 s at 500 Hz): a server process
under load (the browser tests, a saturated machine) can read nothing for more than 0.5 s."""


class _Outbox:
    """The publisher threads: each encodes its jobs' state payload and sends it.

    Two threads, so that the loop-rate key may wait for Zenoh (it is sent with congestion
    control BLOCK: lossless) without ever holding back a command's answer or the decimated
    state: replies and the decimated state go out from the urgent thread, at once, whatever
    the loop-rate thread waits for. Loop-rate states go in order; the loop's thread only
    appends (it never waits), and when more than `depth` wait the oldest are dropped and
    counted (`dropped`): the bound on how far a stalled subscriber can hold the key back."""

    def __init__(self, send: Any, depth: int = OUTBOX_DEPTH, on_job: Any = None) -> None:
        self._send = send
        self._on_job = on_job
        self._depth = depth
        self._urgent: deque[_Job] = deque()
        self._bulk: deque[_Job] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._stopped = False
        self.dropped = 0
        self._threads = [
            threading.Thread(
                target=self._run, args=(queue, name), name=f"replica-{name}", daemon=True
            )
            for queue, name in ((self._urgent, "outbox"), (self._bulk, "outbox-state"))
        ]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def offer(self, job: _Job) -> None:
        with self._cond:
            if job.replies or job.slow:
                if job.full:  # its loop-rate copy keeps its place among the others
                    self._bulk.append(_Job(job.snap, job.extras, [], True, False))
                    job = _Job(job.snap, job.extras, job.replies, False, job.slow)
                self._urgent.append(job)
            else:
                self._bulk.append(job)
            while len(self._bulk) > self._depth:
                self._bulk.popleft()
                self.dropped += 1
            self._cond.notify_all()

    def stop(self) -> list[_Job]:
        """Stop the threads; returns the jobs they did not send."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(2.0)
        with self._cond:
            left = [*self._urgent, *self._bulk]
            self._urgent.clear()
            self._bulk.clear()
        return left

    def _run(self, queue: deque[_Job], name: str) -> None:
        while True:
            with self._cond:
                while not queue and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                job = queue.popleft()
            if self._on_job is not None:
                self._on_job()  # per job until it takes: the loop's class is known late
            try:
                self._send(job)
            except Exception:  # the thread must outlive a bad payload or a closed session
                log.exception("controller: sending a state failed (%s)", name)


class ControllerNode:
    """Serves `loop` (a `sim.ControlLoop`, not started) on the keys of `config`."""

    def __init__(self, loop: Any, config: NodeConfig | None = None) -> None:
        self.loop = loop
        self.config = config or NodeConfig()
        self.keys = Keys(self.config.cell_key)
        self.id = self.config.controller_id
        # A restarted controller keeps its id but counts ticks from 0 again: the client orders
        # the states of one instance by `seq` and takes any state of a new one.
        self.instance = uuid.uuid4().hex[:12]
        self._command_key = self.keys.command(self.id)
        self._session: Any = None
        self._declared: list[Any] = []
        self._lock = threading.Lock()
        self._local = threading.local()
        self._pending: list[tuple[int, Any]] = []  # (inputs taken when queued, query)
        self._latency = _Latency(self.config.latency_window)
        self._last_heartbeat = -math.inf
        self._server_seen = False
        self._servers: set[str] = set()
        self._silent_tripped = False
        self._slow_period = 1.0 / self.config.state_rate_hz
        self.states_sent = 0  # loop-rate states put (none while nobody subscribes)
        self._next_slow = 0.0
        self._state_pub: Any = None
        self._slow_pub: Any = None
        self.targets_rejected = 0
        self.estop_sent_s = math.nan  # time.time() when the last e-stop's zeros went out
        # Boosted like Zenoh's callback threads: they encode Python while holding the GIL, and
        # preempted there they would hold the loop's thread up (priority inversion).
        self._outbox = _Outbox(self._send, on_job=self._boost)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ControllerNode:
        k = self.keys
        self._session = s = open_session(self.config.zenoh)
        try:
            import zenoh

            # The loop-rate key is lossless: BLOCK waits for room in Zenoh's queue (on the
            # outbox's own thread, bounded by its depth) where DROP lost ticks whenever
            # Zenoh's I/O threads fell behind on a loaded machine. At a lower priority than
            # the rest, it has a queue of its own: replies and the decimated key never
            # wait behind it.
            self._state_pub = s.declare_publisher(
                k.state(self.id),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA_LOW,
            )
            self._slow_pub = s.declare_publisher(k.state_slow(self.id))
            self._declared += [
                self._state_pub,
                self._slow_pub,
                s.declare_subscriber(k.target, self._on_target),
                s.declare_subscriber(k.heartbeat, self._on_heartbeat),
                s.declare_queryable(k.command(self.id), self._on_command),
                s.liveliness().declare_subscriber(
                    k.alive_server(), self._on_server_alive, history=True
                ),
            ]
            self._outbox.start()
            self.loop.add_listener(self._on_tick)
            self.loop.start()
            # Last: a server that sees the token may command at once.
            self._declared.append(s.liveliness().declare_token(k.alive_controller(self.id)))
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the loop (every arm gets zero velocity) and leave the keys. Idempotent."""
        with contextlib.suppress(Exception):
            self.loop.remove_listener(self._on_tick)
        with contextlib.suppress(Exception):
            self.loop.stop()
        unsent = self._outbox.stop()
        close_session(self._session, self._declared)
        self._session = None
        with self._lock:
            pending, self._pending = self._pending, []
        queries = [q for _, q in pending] + [q for job in unsent for q in job.replies]
        for query in queries:
            with contextlib.suppress(Exception):
                query.drop()

    def __enter__(self) -> ControllerNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ Zenoh callbacks
    def _boost(self) -> None:
        """Give Zenoh's callback thread the loop thread's SCHED_FIFO class: while it runs
        Python it holds the GIL, and a normal thread preempted there would hold the loop up
        (priority inversion)."""
        local = self._local
        if getattr(local, "boosted", False) or not self.loop.sched_fifo:
            return
        local.boosted = True
        raise_thread_priority(self.loop.config.sched_fifo_priority, None)

    def _on_target(self, sample: Any) -> None:
        self._boost()
        try:
            seq, stamp, p, q = decode_target(bytes(sample.payload.to_bytes()))
            self.loop.set_primary_target(p, q, seq=seq, stamp_s=stamp, cooperative=False)
        except SimError:
            # The server checks targets before sending; count what still fails here.
            self.targets_rejected += 1

    def _on_heartbeat(self, sample: Any) -> None:
        self._boost()
        self._last_heartbeat = time.monotonic()
        self._server_seen = True

    def _on_server_alive(self, sample: Any) -> None:
        import zenoh

        server = str(sample.key_expr)  # each server's token key is its own
        if sample.kind == zenoh.SampleKind.DELETE:
            self._servers.discard(server)
            if not self._servers and self._server_seen:
                self._trip("the server left (liveliness)")
        else:
            self._servers.add(server)
            self._last_heartbeat = time.monotonic()
            self._server_seen = True

    def _on_command(self, query: Any) -> None:
        self._boost()
        try:
            payload = query.payload
            msg = json.loads(bytes(payload.to_bytes()) if payload is not None else b"{}")
            if not isinstance(msg, dict):
                raise SimError("command: the payload must be a JSON object")
        except Exception as exc:
            self._reply(query, {"ok": False, "error": str(exc), "kind": type(exc).__name__})
            return
        if msg.get("op") == "map":
            # Admission evaluates the map over the whole box (up to seconds): never on Zenoh's
            # thread, where it would hold back targets and e-stops.
            threading.Thread(
                target=self._run_command, args=(query, msg), name="replica-map", daemon=True
            ).start()
        else:
            self._run_command(query, msg)

    def _run_command(self, query: Any, msg: dict[str, Any]) -> None:
        try:
            self._apply(msg)
        except Exception as exc:  # every refusal goes back to the sender, never up the stack
            self._reply(query, {"ok": False, "error": str(exc), "kind": type(exc).__name__})
            return
        with self._lock:
            self._pending.append((self.loop.inputs_taken, query))

    def _apply(self, msg: dict[str, Any]) -> None:
        self._last_heartbeat = time.monotonic()  # a command is proof of the server's life
        op = msg.get("op")
        loop = self.loop
        if op == "estop":
            loop.estop()  # zeros to every arm now, from this thread
            self.estop_sent_s = time.time()
        elif op == "engage":
            loop.engage()
        elif op == "disengage":
            loop.disengage()
        elif op == "reset":
            self._silent_tripped = False
            loop.reset()
        elif op == "map":
            robot = str(msg.get("robot"))
            if robot in loop.arm_names:
                params = msg.get("map")
                fitted = None
                if params is not None:
                    import mapping

                    fitted = mapping.from_dict(params)
                loop.set_follower_map(
                    robot, fitted, map_id=msg.get("map_id"), force=bool(msg.get("force"))
                )
        elif op == "gripper":
            robot = str(msg.get("robot"))
            if robot in loop.arm_names:
                loop.set_gripper(robot, msg.get("closure"))
        elif op == "feedforward":
            loop.set_feedforward(bool(msg.get("enabled")))
        elif op == "state":
            pass  # answers the current state
        else:
            raise SimError(f"command: unknown op {op!r}")

    # ------------------------------------------------------------------ the loop's thread
    def _on_tick(self, snap: LoopSnapshot) -> None:
        # The loop drops a listener that raises: this one must survive anything.
        try:
            self._publish(snap)
        except Exception:
            log.exception("controller %s: publishing the state failed", self.id)

    def _publish(self, snap: LoopSnapshot) -> None:
        now = time.monotonic()
        if (
            snap.engaged  # disengaged arms are stopping anyway; a busy server start is no trip
            and self._server_seen
            and not self._silent_tripped
            and now - self._last_heartbeat > self.config.server_timeout_s
        ):
            silent = now - self._last_heartbeat
            self._trip(
                f"no heartbeat for {silent:.3f} s (timeout {self.config.server_timeout_s} s)"
            )
        self._latency.record(snap)
        taken = self.loop.published_take
        replies = []
        with self._lock:
            if self._pending:
                keep = []
                for marker, query in self._pending:
                    if taken > marker:
                        replies.append(query)
                    else:
                        keep.append((marker, query))
                self._pending = keep
        full = self._state_pub is not None and _matching(self._state_pub)
        slow = now >= self._next_slow
        if not (replies or full or slow):
            return
        if slow:
            self._next_slow = max(self._next_slow + self._slow_period, now)
        extras = self._extras(refresh=slow or bool(replies))
        self._outbox.offer(_Job(snap, extras, replies, full, slow))

    def _send(self, job: _Job) -> None:
        # An outbox thread: encoding is most of the cost (~0.1 ms for four arms). A loop-rate
        # put may wait (BLOCK) with the GIL released; it is alone on its thread.
        payload = _encode(job.snap, job.extras)
        for query in job.replies:
            self._reply(query, None, payload)
        with contextlib.suppress(Exception):
            if job.full:
                self._state_pub.put(payload)
                self.states_sent += 1
            if job.slow:
                self._slow_pub.put(payload)

    def state(self, snap: LoopSnapshot | None = None, refresh: bool = True) -> dict[str, Any]:
        """The state payload: the snapshot plus who sent it and the latencies."""
        snap = self.loop.snapshot() if snap is None else snap
        return orjson.loads(_encode(snap, self._extras(refresh)))

    def _extras(self, refresh: bool) -> dict[str, Any]:
        """What the payload adds to the snapshot, taken on the loop's thread (cheap)."""
        lat = self._latency.summary(refresh)
        return {
            "ok": True,
            "controller": self.id,
            "instance": self.instance,
            "arms": list(self.loop.arm_names),
            "latency": lat,
            "targets_rejected": self.targets_rejected,
            "states_dropped": self._outbox.dropped,
            "states_sent": self.states_sent,
            "estop_sent_s": None if math.isnan(self.estop_sent_s) else self.estop_sent_s,
            "sched_fifo": self.loop.sched_fifo,
            "priority_raised": self.loop.priority_raised,
            "wall_s": time.time(),
        }

    def _trip(self, detail: str) -> None:
        self._silent_tripped = True
        self.loop.report_fault(Fault.SERVER_SILENT, detail)

    def _reply(self, query: Any, msg: dict[str, Any] | None, payload: bytes | None = None) -> None:
        # The reply names this controller's own key (the query's may be a wildcard).
        with contextlib.suppress(Exception):
            query.reply(self._command_key, payload if payload is not None else orjson.dumps(msg))
        with contextlib.suppress(Exception):
            query.drop()


def _encode(snap: LoopSnapshot, extras: dict[str, Any]) -> bytes:
    d = snapshot_to_dict(snap)
    lat = extras["latency"]
    for r in d["robots"].values():  # type: ignore[union-attr]
        r["target_seq"] = lat["target_seq"]
        r["target_age_ms"] = lat["target_age_ms"]
        r["arrival_to_command_ms"] = lat["arrival_to_command_ms"]
    d.update(extras)
    # orjson: ~10x json's speed on these float-heavy payloads; NaN goes out as null.
    return orjson.dumps(d, option=orjson.OPT_SERIALIZE_NUMPY)


def _matching(publisher: Any) -> bool:
    try:
        return bool(publisher.matching_status.matching)
    except Exception:
        return True
