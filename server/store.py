"""The SQLite store: one database file in WAL mode, one connection per thread.

`transaction()` is the unit of work (one per request): BEGIN IMMEDIATE ... COMMIT, rolled back
on any exception, so a write is either fully on disk when acknowledged or not at all, even if
the process is killed. `synchronous=FULL` makes every commit reach the disk before returning.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from server.errors import ServerError
from server.migrations import SCHEMA_VERSION, migrate, schema_version

BUSY_TIMEOUT_MS = 10_000


class Store:
    """Thread-safe access to the replica database at `path`."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._local = threading.local()
        self._lock = threading.Lock()
        self._connections: list[sqlite3.Connection] = []
        self._open = False

    # lifecycle -------------------------------------------------------------------------
    def open(self) -> Store:
        """Create the folder and database if needed, enable WAL and run migrations."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        conn = self._connection(create=True)
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise ServerError(f"data_dir: cannot enable WAL mode on {self.path} (got {mode})")
        migrate(conn)
        self._open = True
        return self

    def close(self) -> None:
        with self._lock:
            self._open = False
            for conn in self._connections:
                with suppress(sqlite3.Error):
                    conn.close()
            self._connections.clear()
        self._local = threading.local()

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def schema_version(self) -> int:
        with self.read() as conn:
            return schema_version(conn)

    def ping(self) -> bool:
        """True when the database answers a query."""
        if not self._open:
            return False
        try:
            with self.read() as conn:
                conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except (sqlite3.Error, ServerError):  # a broken or vanished file is an answer: no
            return False
        return True

    def integrity_check(self) -> str:
        with self.read() as conn:
            return str(conn.execute("PRAGMA integrity_check").fetchone()[0])

    # units of work ---------------------------------------------------------------------
    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (BEGIN IMMEDIATE): committed on exit, rolled back on error."""
        conn = self._checked()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """A read transaction: one consistent snapshot of the database."""
        conn = self._checked()
        conn.execute("BEGIN")
        try:
            yield conn
        finally:
            conn.execute("COMMIT")

    # internals -------------------------------------------------------------------------
    def _checked(self) -> sqlite3.Connection:
        if not self._open:
            raise ServerError("store: the database is not open")
        conn = self._connection(create=False)
        if conn.in_transaction:
            raise ServerError("store: nested transactions are not supported")
        return conn

    def _connection(self, *, create: bool) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            return conn
        if not create and not self.path.exists():
            raise ServerError(f"store: database {self.path} disappeared")
        # Autocommit (isolation_level None): transactions are only the explicit BEGINs above.
        # Not bound to this thread: close() closes every thread's connection.
        conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA synchronous = FULL")
        self._local.conn = conn
        with self._lock:
            self._connections.append(conn)
        return conn


__all__ = ["SCHEMA_VERSION", "Store"]
