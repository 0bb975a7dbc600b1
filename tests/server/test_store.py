import sqlite3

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
