import sqlite3
from pathlib import Path

import pytest

from server.errors import ServerError
from server.migrations import SCHEMA_VERSION
from server.store import Store


def test_open_creates_wal_database_at_current_schema(tmp_path):
    store = Store(tmp_path / "d" / "db.sqlite3").open()
    try:
        assert store.schema_version == SCHEMA_VERSION
        with store.read() as conn:
            assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
        assert {"workspaces", "keypoints", "maps", "assignments", "cameras", "tag_maps"} <= tables
        assert store.integrity_check() == "ok"
    finally:
        store.close()


def test_capture_tables_have_the_agreed_columns(tmp_path):
    store = Store(tmp_path / "db.sqlite3").open()
    try:
        with store.read() as conn:
            cams = {r[1] for r in conn.execute("PRAGMA table_info(cameras)")}
            tags = {r[1] for r in conn.execute("PRAGMA table_info(tag_maps)")}
        assert {"name", "workspace", "width", "height", "intrinsics", "distortion"} <= cams
        assert {"T_workspace_camera", "updated_at"} <= cams
        assert {"workspace", "tag_id", "keypoint", "tag_size_m"} <= tags
    finally:
        store.close()


def test_reopen_keeps_data_and_does_not_remigrate(tmp_path):
    path = tmp_path / "db.sqlite3"
    store = Store(path).open()
    with store.transaction() as conn:
        conn.execute("INSERT INTO meta (key, value) VALUES ('k', 'v')")
    store.close()
    store = Store(path).open()
    try:
        with store.read() as conn:
            assert conn.execute("SELECT value FROM meta WHERE key='k'").fetchone()[0] == "v"
    finally:
        store.close()


def test_transaction_rolls_back_on_error(tmp_path):
    store = Store(tmp_path / "db.sqlite3").open()
    try:
        with pytest.raises(RuntimeError), store.transaction() as conn:
            conn.execute("INSERT INTO meta (key, value) VALUES ('a', '1')")
            raise RuntimeError("boom")
        with store.read() as conn:
            assert conn.execute("SELECT COUNT(*) FROM meta WHERE key='a'").fetchone()[0] == 0
    finally:
        store.close()


def test_newer_schema_is_refused(tmp_path):
    path = tmp_path / "db.sqlite3"
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 5}")
    conn.close()
    with pytest.raises(ServerError, match="newer"):
        Store(path).open()


def test_closed_store_refuses_work(tmp_path):
    store = Store(tmp_path / "db.sqlite3").open()
    store.close()
    assert not store.ping()
    with pytest.raises(ServerError, match="not open"), store.transaction():
        pass


def test_a_new_store_is_closed_until_opened_and_opens_in_new_folders(tmp_path):
    store = Store(tmp_path / "a" / "b" / "db.sqlite3")
    assert store.is_open is False and store.ping() is False
    store.open()
    try:
        assert store.is_open is True and store.ping() is True
    finally:
        store.close()
    assert store.is_open is False and store.ping() is False


def test_a_closed_store_opens_again_on_fresh_connections(tmp_path):
    store = Store(tmp_path / "db.sqlite3").open()
    with store.transaction() as conn:
        conn.execute("INSERT INTO meta (key, value) VALUES ('k', 'v')")
    store.close()
    store.open()
    try:
        with store.read() as conn:
            assert conn.execute("SELECT value FROM meta WHERE key = 'k'").fetchone()[0] == "v"
    finally:
        store.close()


def test_close_closes_every_threads_connection(tmp_path):
    import threading

    store = Store(tmp_path / "db.sqlite3").open()
    held: list[sqlite3.Connection] = []

    def worker() -> None:
        with store.read() as conn:
            held.append(conn)

    t = threading.Thread(target=worker)
    t.start()
    t.join(30)
    store.close()  # from this thread, not the worker's
    with pytest.raises(sqlite3.ProgrammingError, match="closed database"):
        held[0].execute("SELECT 1")


def test_wal_is_required(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store = Store(Path(":memory:"))  # an in-memory database cannot journal to a WAL file
    with pytest.raises(
        ServerError, match=r"data_dir: cannot enable WAL mode on :memory: \(got memory\)"
    ):
        store.open()
    store.close()


def test_nested_transactions_are_refused_in_one_thread(tmp_path):
    store = Store(tmp_path / "db.sqlite3").open()
    try:
        with (
            store.transaction(),
            pytest.raises(ServerError, match="store: nested transactions are not supported"),
            store.read(),
        ):
            pass
    finally:
        store.close()


def test_a_vanished_database_is_an_error_not_a_new_empty_one(tmp_path):
    """A thread that opens its connection after the file is gone gets an error (and a ping
    says no), never a fresh database without the data."""
    import threading

    path = tmp_path / "db.sqlite3"
    store = Store(path).open()
    try:
        for suffix in ("", "-wal", "-shm"):
            Path(f"{path}{suffix}").unlink(missing_ok=True)
        seen: list[object] = []

        def worker() -> None:
            seen.append(store.ping())
            try:
                with store.read():
                    pass
            except ServerError as exc:
                seen.append(str(exc))

        t = threading.Thread(target=worker)
        t.start()
        t.join(30)
        assert seen == [False, f"store: database {path} disappeared"]
        assert not path.exists()
    finally:
        store.close()


def _pragmas(conn: sqlite3.Connection) -> dict[str, object]:
    return {
        name: conn.execute(f"PRAGMA {name}").fetchone()[0]
        for name in ("journal_mode", "synchronous", "foreign_keys", "busy_timeout")
    }


# What every connection of the store runs with: WAL, synchronous FULL (2: each commit is on
# disk before it returns), foreign keys enforced, and a busy timeout instead of "locked".
DURABLE = {"journal_mode": "wal", "synchronous": 2, "foreign_keys": 1, "busy_timeout": 10_000}


def test_every_connection_runs_with_the_durable_pragmas(tmp_path):
    store = Store(tmp_path / "db.sqlite3").open()
    try:
        with store.read() as conn:
            assert _pragmas(conn) == DURABLE
        # Another thread gets its own connection: set up the same way.
        seen: list[dict[str, object]] = []

        def other() -> None:
            with store.transaction() as conn:
                seen.append(_pragmas(conn))

        import threading

        t = threading.Thread(target=other)
        t.start()
        t.join(30)
        assert seen == [DURABLE]
    finally:
        store.close()


_COMMITS = """
import sys
from pathlib import Path
from server.store import Store
store = Store(Path(sys.argv[1])).open()
for i in range(int(sys.argv[2])):
    with store.transaction() as conn:
        conn.execute("INSERT INTO meta (key, value) VALUES (?, 'v')", (f"k{i}",))
store.close()
"""


def _syncs(tmp_path, name: str, commits: int) -> int:
    """fsync + fdatasync calls of a process that opens a fresh store and commits `commits`
    transactions, counted by strace."""
    import shutil
    import subprocess
    import sys

    from tests.server.conftest import REPO

    out = tmp_path / f"{name}.strace"
    cmd = ["strace", "-f", "-qq", "-e", "trace=fsync,fdatasync", "-o", str(out)]
    cmd += [sys.executable, "-c", _COMMITS, str(tmp_path / f"{name}.sqlite3"), str(commits)]
    assert shutil.which("strace")
    subprocess.run(cmd, cwd=REPO, check=True, timeout=120)
    lines = out.read_text().splitlines()
    return sum(1 for ln in lines if "fsync(" in ln or "fdatasync(" in ln)


def test_every_commit_is_synced_to_disk(tmp_path):
    """The pragma is what sqlite is told; this counts what it does: at least one sync per
    commit (a killed process keeps the page cache, so only this shows a power cut's loss)."""
    import shutil

    if shutil.which("strace") is None:
        pytest.skip("strace is not installed (Debian: apt-get install strace)")
    base = _syncs(tmp_path, "open", 0)
    n = 20
    assert _syncs(tmp_path, "commits", n) - base >= n
