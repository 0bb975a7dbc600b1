"""The SQLite schema as an ordered list of migrations; `PRAGMA user_version` is the version.

Append new migrations at the end, never edit a released one: `migrate()` runs, in one
transaction each, every migration above the database's current version.
"""

from __future__ import annotations

import sqlite3

from server.errors import ServerError

MIGRATIONS: tuple[str, ...] = (
    # 1: registries (workspaces, keypoints, maps), follower assignments, capture tables.
    """
    CREATE TABLE meta (
        key TEXT PRIMARY KEY,
        value TEXT NOT NULL
    );
    CREATE TABLE workspaces (
        name TEXT PRIMARY KEY,
        robot TEXT NOT NULL,
        frame TEXT NOT NULL,
        revision INTEGER NOT NULL DEFAULT 1,
        created_at REAL NOT NULL,
        updated_at REAL NOT NULL
    );
    CREATE TABLE keypoints (
        workspace TEXT NOT NULL REFERENCES workspaces(name) ON DELETE CASCADE,
        name TEXT NOT NULL,
        x REAL NOT NULL,
        y REAL NOT NULL,
        z REAL NOT NULL,
        qw REAL, qx REAL, qy REAL, qz REAL,
        source TEXT NOT NULL CHECK (source IN ('manual', 'apriltag')),
        updated_at REAL NOT NULL,
        PRIMARY KEY (workspace, name)
    );
    CREATE TABLE maps (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        primary_ws TEXT NOT NULL,
        follower_ws TEXT NOT NULL,
        method TEXT NOT NULL,
        options TEXT NOT NULL,
        keypoints TEXT NOT NULL,
        primary_revision INTEGER NOT NULL,
        follower_revision INTEGER NOT NULL,
        params TEXT NOT NULL,
        report TEXT NOT NULL,
        quality TEXT NOT NULL,
        created_at REAL NOT NULL,
        updated_at REAL NOT NULL
    );
    CREATE INDEX maps_by_workspace ON maps (primary_ws, follower_ws);
    CREATE TABLE assignments (
        robot TEXT PRIMARY KEY,
        map_id INTEGER NOT NULL REFERENCES maps(id),
        updated_at REAL NOT NULL
    );
    CREATE TABLE cameras (
        name TEXT PRIMARY KEY,
        workspace TEXT NOT NULL,
        width INTEGER NOT NULL,
        height INTEGER NOT NULL,
        intrinsics TEXT NOT NULL,
        distortion TEXT NOT NULL,
        T_workspace_camera TEXT NOT NULL,
        updated_at REAL NOT NULL
    );
    CREATE TABLE tag_maps (
        workspace TEXT NOT NULL,
        tag_id INTEGER NOT NULL,
        keypoint TEXT NOT NULL,
        tag_size_m REAL NOT NULL,
        PRIMARY KEY (workspace, tag_id)
    );
    """,
    # 2 (capture): keypoint position in each tag's frame, JSON [x, y, z] [m].
    """
    ALTER TABLE tag_maps ADD COLUMN offset_m TEXT NOT NULL DEFAULT '[0.0, 0.0, 0.0]';
    """,
    # 3 (auth): accounts and roles, API tokens and login sessions (stored as SHA-256 digests),
    # and the audit trail of commands that move or stop a robot or change what drives it.
    """
    CREATE TABLE accounts (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        name TEXT NOT NULL UNIQUE,
        role TEXT NOT NULL CHECK (role IN ('observer', 'operator', 'admin')),
        password_hash TEXT,
        created_at REAL NOT NULL
    );
    CREATE TABLE api_tokens (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        account_id INTEGER NOT NULL REFERENCES accounts(id) ON DELETE CASCADE,
        digest TEXT NOT NULL UNIQUE,
        label TEXT NOT NULL,
        created_at REAL NOT NULL,
        revoked_at REAL
    );
    CREATE TABLE sessions (
        digest TEXT PRIMARY KEY,
        account_id INTEGER NOT NULL REFERENCES accounts(id) ON DELETE CASCADE,
        created_at REAL NOT NULL,
        expires_at REAL NOT NULL
    );
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        at REAL NOT NULL,
        account TEXT NOT NULL,
        role TEXT NOT NULL,
        via TEXT NOT NULL,
        client TEXT NOT NULL,
        action TEXT NOT NULL,
        detail TEXT NOT NULL,
        outcome TEXT NOT NULL
    );
    """,
    # 4 (recording): the episode registry; the MCAP files live in data_dir/recordings.
    """
    CREATE TABLE recordings (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        name TEXT NOT NULL,
        task TEXT NOT NULL,
        robots TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('recording', 'stopped', 'kept', 'discarded')),
        interrupted INTEGER NOT NULL DEFAULT 0,
        file TEXT NOT NULL,
        rate_hz REAL NOT NULL,
        frames INTEGER NOT NULL DEFAULT 0,
        dropped INTEGER NOT NULL DEFAULT 0,
        bytes INTEGER NOT NULL DEFAULT 0,
        duration_s REAL NOT NULL DEFAULT 0,
        error TEXT,
        started_at REAL NOT NULL,
        stopped_at REAL
    );
    """,
)

SCHEMA_VERSION = len(MIGRATIONS)


def schema_version(conn: sqlite3.Connection) -> int:
    return int(conn.execute("PRAGMA user_version").fetchone()[0])


def migrate(conn: sqlite3.Connection) -> int:
    """Bring the database to SCHEMA_VERSION; returns the version it had before.

    `conn` must be in autocommit mode (isolation_level=None): each migration runs in its own
    BEGIN IMMEDIATE ... COMMIT, so a crash leaves the database at a whole version.
    """
    before = schema_version(conn)
    if before > SCHEMA_VERSION:
        raise ServerError(
            f"database schema version {before} is newer than this replica ({SCHEMA_VERSION})"
        )
    for version in range(before + 1, SCHEMA_VERSION + 1):
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statement in _statements(MIGRATIONS[version - 1]):
                conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {version}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
    return before


def _statements(script: str) -> list[str]:
    # executescript() would COMMIT on its own; splitting keeps the migration one transaction.
    return [s.strip() for s in script.split(";") if s.strip()]
