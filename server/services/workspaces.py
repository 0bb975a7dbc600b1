"""Workspaces and their keypoints (the keypoint registry).

Keypoints correspond across workspaces by name. Every change to a workspace's keypoints or
frame bumps its `revision`, which is how maps fitted from older keypoints learn they are stale.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.records import Keypoint, Workspace
from server.store import Store
from server.validation import check_name, check_position, check_source, check_wxyz

MAX_KEYPOINTS = 1000


class WorkspaceService:
    """Create, read, replace and delete workspaces; upsert and remove keypoints."""

    def __init__(self, store: Store, clock: Callable[[], float] = time.time) -> None:
        self._store = store
        self._clock = clock

    # reads -------------------------------------------------------------------------------
    def list(self) -> tuple[Workspace, ...]:
        with self._store.read() as conn:
            names = [r["name"] for r in conn.execute("SELECT name FROM workspaces ORDER BY name")]
            return tuple(_load(conn, n) for n in names)

    def get(self, name: str) -> Workspace:
        with self._store.read() as conn:
            return self.get_in(conn, name)

    def get_in(self, conn: sqlite3.Connection, name: str) -> Workspace:
        """`get` inside a caller's transaction."""
        ws = _load(conn, name)
        if ws is None:
            raise NotFoundError(f"workspace '{name}' does not exist", field="name")
        return ws

    def exists(self, name: str) -> bool:
        with self._store.read() as conn:
            return _load(conn, name) is not None

    # writes ------------------------------------------------------------------------------
    def create(
        self, name: str, robot: str, frame: str = "world", keypoints: Sequence[Any] = ()
    ) -> Workspace:
        """A new workspace (409 if the name is taken). Keypoints: mappings or objects with
        `name`, `position`, optional `wxyz` and `source`."""
        check_name(name, "name")
        check_name(robot, "robot")
        check_name(frame, "frame")
        rows = _check_keypoints(keypoints)
        now = self._clock()
        with self._store.transaction() as conn:
            if _load(conn, name) is not None:
                raise ConflictError(
                    f"workspace '{name}' already exists", field="name", code="duplicate"
                )
            conn.execute(
                "INSERT INTO workspaces (name, robot, frame, revision, created_at, updated_at)"
                " VALUES (?, ?, ?, 1, ?, ?)",
                (name, robot, frame, now, now),
            )
            _insert_keypoints(conn, name, rows, now)
            return _load(conn, name)

    def replace(
        self, name: str, robot: str, frame: str = "world", keypoints: Sequence[Any] = ()
    ) -> Workspace:
        """Replace robot, frame and the whole keypoint list of an existing workspace."""
        check_name(robot, "robot")
        check_name(frame, "frame")
        rows = _check_keypoints(keypoints)
        now = self._clock()
        with self._store.transaction() as conn:
            old = self.get_in(conn, name)
            changed = (
                old.frame != frame
                or old.robot != robot
                or _geometry(old) != {r["name"]: (r["position"], r["wxyz"]) for r in rows}
            )
            conn.execute("DELETE FROM keypoints WHERE workspace = ?", (name,))
            _insert_keypoints(conn, name, rows, now)
            conn.execute(
                "UPDATE workspaces SET robot = ?, frame = ?, revision = revision + ?,"
                " updated_at = ? WHERE name = ?",
                (robot, frame, int(changed), now, name),
            )
            return _load(conn, name)

    def delete(self, name: str, *, cascade: bool = False) -> None:
        """Delete a workspace. Maps that use it block the delete (409) unless `cascade`, which
        deletes them too; a map assigned to a follower always blocks it."""
        with self._store.transaction() as conn:
            self.get_in(conn, name)
            maps = [
                r["id"]
                for r in conn.execute(
                    "SELECT id FROM maps WHERE primary_ws = ? OR follower_ws = ? ORDER BY id",
                    (name, name),
                )
            ]
            if maps and not cascade:
                raise ConflictError(
                    f"workspace '{name}' is used by maps {maps}: delete them first "
                    "(or pass cascade=true)",
                    field="name",
                    code="in_use",
                )
            if maps:
                marks = ",".join("?" * len(maps))
                assigned = conn.execute(
                    f"SELECT robot, map_id FROM assignments WHERE map_id IN ({marks})", maps
                ).fetchall()
                if assigned:
                    who = ", ".join(f"map {r['map_id']} -> {r['robot']}" for r in assigned)
                    raise ConflictError(
                        f"workspace '{name}' has maps assigned to followers ({who}): "
                        "unassign them first",
                        field="name",
                        code="in_use",
                    )
                conn.execute(f"DELETE FROM maps WHERE id IN ({marks})", maps)
            conn.execute("DELETE FROM workspaces WHERE name = ?", (name,))

    def upsert_keypoint(
        self,
        workspace: str,
        name: str,
        position: Sequence[float],
        wxyz: Sequence[float] | None = None,
        source: str = "manual",
    ) -> tuple[Workspace, bool]:
        """Insert or update one keypoint; returns (workspace, created)."""
        check_name(name, "name")
        pos = check_position(position, "position")
        quat = None if wxyz is None else check_wxyz(wxyz, "wxyz")
        check_source(source, "source")
        now = self._clock()
        with self._store.transaction() as conn:
            ws = self.get_in(conn, workspace)
            old = ws.keypoint(name)
            if old is None and len(ws.keypoints) >= MAX_KEYPOINTS:
                raise ConflictError(
                    f"workspace '{workspace}' already has {MAX_KEYPOINTS} keypoints",
                    field="name",
                    code="too_many_keypoints",
                )
            changed = old is None or (old.position, old.wxyz) != (pos, quat)
            if old is None:
                row = {"name": name, "position": pos, "wxyz": quat, "source": source}
                _insert_keypoints(conn, workspace, [row], now)
            else:  # UPDATE keeps the keypoint's place in the list
                conn.execute(
                    "UPDATE keypoints SET x = ?, y = ?, z = ?, qw = ?, qx = ?, qy = ?, qz = ?,"
                    " source = ?, updated_at = ? WHERE workspace = ? AND name = ?",
                    (*pos, *(quat or (None,) * 4), source, now, workspace, name),
                )
            conn.execute(
                "UPDATE workspaces SET revision = revision + ?, updated_at = ? WHERE name = ?",
                (int(changed), now, workspace),
            )
            return _load(conn, workspace), old is None

    def remove_keypoint(self, workspace: str, name: str) -> Workspace:
        now = self._clock()
        with self._store.transaction() as conn:
            ws = self.get_in(conn, workspace)
            if ws.keypoint(name) is None:
                raise NotFoundError(
                    f"workspace '{workspace}' has no keypoint '{name}'", field="keypoint"
                )
            conn.execute(
                "DELETE FROM keypoints WHERE workspace = ? AND name = ?", (workspace, name)
            )
            conn.execute(
                "UPDATE workspaces SET revision = revision + 1, updated_at = ? WHERE name = ?",
                (now, workspace),
            )
            return _load(conn, workspace)


def _get(item: Any, key: str, default: Any = None) -> Any:
    if isinstance(item, Mapping):
        return item.get(key, default)
    return getattr(item, key, default)


def _check_keypoints(keypoints: Sequence[Any]) -> list[dict[str, Any]]:
    if len(keypoints) > MAX_KEYPOINTS:
        raise InvalidInputError(
            f"keypoints: at most {MAX_KEYPOINTS} keypoints per workspace", field="keypoints"
        )
    rows: list[dict[str, Any]] = []
    seen: dict[str, int] = {}
    for i, kp in enumerate(keypoints):
        where = f"keypoints.{i}"
        name = check_name(_get(kp, "name"), f"{where}.name")
        if name in seen:
            raise ConflictError(
                f"{where}.name: keypoint '{name}' appears twice (also at index {seen[name]})",
                field=f"{where}.name",
                code="duplicate",
            )
        seen[name] = i
        wxyz = _get(kp, "wxyz")
        rows.append(
            {
                "name": name,
                "position": check_position(_get(kp, "position"), f"{where}.position"),
                "wxyz": None if wxyz is None else check_wxyz(wxyz, f"{where}.wxyz"),
                "source": check_source(_get(kp, "source", "manual"), f"{where}.source"),
            }
        )
    return rows


def _insert_keypoints(
    conn: sqlite3.Connection, workspace: str, rows: Sequence[Mapping[str, Any]], now: float
) -> None:
    conn.executemany(
        "INSERT INTO keypoints (workspace, name, x, y, z, qw, qx, qy, qz, source, updated_at)"
        " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        [
            (workspace, r["name"], *r["position"], *(r["wxyz"] or (None,) * 4), r["source"], now)
            for r in rows
        ],
    )


def _geometry(ws: Workspace) -> dict[str, tuple[Any, Any]]:
    return {k.name: (k.position, k.wxyz) for k in ws.keypoints}


def _load(conn: sqlite3.Connection, name: str) -> Workspace | None:
    row = conn.execute("SELECT * FROM workspaces WHERE name = ?", (name,)).fetchone()
    if row is None:
        return None
    kps = tuple(
        Keypoint(
            name=r["name"],
            position=(r["x"], r["y"], r["z"]),
            wxyz=None if r["qw"] is None else (r["qw"], r["qx"], r["qy"], r["qz"]),
            source=r["source"],
            updated_at=r["updated_at"],
        )
        for r in conn.execute("SELECT * FROM keypoints WHERE workspace = ? ORDER BY rowid", (name,))
    )
    return Workspace(
        name=row["name"],
        robot=row["robot"],
        frame=row["frame"],
        keypoints=kps,
        revision=row["revision"],
        created_at=row["created_at"],
        updated_at=row["updated_at"],
    )
