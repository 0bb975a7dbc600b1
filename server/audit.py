"""The audit trail: who moved, stopped or changed what drives a robot, when, from where.

`record()` only appends to an in-memory queue (a few microseconds), so no command, above all
the e-stop, waits for the disk; one writer thread commits the queue to the `audit` table in
batches. `flush()` waits until everything recorded so far is on disk (reads call it, so a
reader sees its own commands); `stop()` flushes too, so entries survive a clean restart.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from dataclasses import dataclass

from server.store import Store

log = logging.getLogger(__name__)
MAX_DETAIL_CHARS = 500


class AuditAction(enum.StrEnum):
    """The commands that are audited."""

    TAKE_CONTROL = "take_control"
    RELEASE_CONTROL = "release_control"
    ENGAGE = "engage"
    DISENGAGE = "disengage"
    ESTOP = "estop"
    RESET = "reset"
    ASSIGN_MAP = "assign_map"
    FIT_MAP = "fit_map"
    REFIT = "refit"
    DELETE_MAP = "delete_map"
    GRIPPER = "gripper"
    TARGET_SOURCE = "target_source"
    LOGIN = "login"
    LOGOUT = "logout"
    TOKEN_CREATE = "token_create"
    TOKEN_REVOKE = "token_revoke"


@dataclass(frozen=True)
class AuditEntry:
    id: int
    at: float
    account: str
    role: str
    via: str
    client: str
    action: str
    detail: str
    outcome: str


class AuditLog:
    """Append-only audit table behind a queue and one writer thread."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._queue: queue.Queue[tuple | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._written = threading.Condition()
        self._enqueued = 0
        self._done = 0

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="replica-audit", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=10)
            self._thread = None

    def record(
        self,
        account: str,
        role: str,
        via: str,
        client: str,
        action: AuditAction | str,
        detail: str = "",
        outcome: str = "ok",
    ) -> None:
        """Queue one entry (never blocks on the disk)."""
        with self._written:
            self._enqueued += 1
        row = (time.time(), account, str(role), via, client, str(action), detail, outcome)
        self._queue.put(tuple(str(v)[:MAX_DETAIL_CHARS] if isinstance(v, str) else v for v in row))

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until every entry recorded so far is committed; False on timeout."""
        with self._written:
            target = self._enqueued
            return self._written.wait_for(lambda: self._done >= target, timeout=timeout_s)

    def page(self, offset: int = 0, limit: int = 100) -> tuple[list[AuditEntry], int]:
        """Entries newest first, `limit` from `offset`, and the total count."""
        self.flush()
        with self.store.read() as conn:
            total = int(conn.execute("SELECT COUNT(*) FROM audit").fetchone()[0])
            rows = conn.execute(
                "SELECT * FROM audit ORDER BY id DESC LIMIT ? OFFSET ?", (limit, offset)
            ).fetchall()
        return [AuditEntry(**dict(r)) for r in rows], total

    def _run(self) -> None:
        while True:
            first = self._queue.get()
            batch = [] if first is None else [first]
            stop = first is None
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                else:
                    batch.append(item)
            if batch:
                self._write(batch)
            if stop:
                return

    def _write(self, batch: list[tuple]) -> None:
        try:
            with self.store.transaction() as conn:
                conn.executemany(
                    "INSERT INTO audit (at, account, role, via, client, action, detail, outcome) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    batch,
                )
        except Exception:
            # Losing an audit entry must be loud, but it must never stop the server.
            log.exception("audit: %d entries could not be written", len(batch))
        with self._written:
            self._done += len(batch)
            self._written.notify_all()


__all__ = ["AuditAction", "AuditEntry", "AuditLog"]
