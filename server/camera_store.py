"""Queries on the server's store for capture: the camera registry, tag maps, and applying
captured keypoints to a workspace in one transaction."""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from server.errors import InvalidInputError, NotFoundError
from server.store import Store
from server.validation import check_name, check_position
from sim.capture import CameraModel, CaptureError, TagMap


@dataclass(frozen=True)
class CameraRecord:
    """A named, calibrated camera whose extrinsics are in `workspace`'s frame."""

    name: str
    workspace: str
    camera: CameraModel
    updated_at: float


@dataclass(frozen=True)
class KeypointChange:
    """One keypoint a capture sets: previous is None for a new keypoint; change_m is the
    distance moved [m] (None for a new one)."""

    name: str
    position: tuple[float, float, float]
    previous: tuple[float, float, float] | None
    previous_source: str | None
    change_m: float | None


@dataclass(frozen=True)
class Applied:
    """What a capture did (or would do): revision after it, maps now stale."""

    changes: tuple[KeypointChange, ...]
    revision: int
    stale_maps: tuple[int, ...]


def camera_error(exc: CaptureError) -> InvalidInputError:
    """A capture validation error as the server's 422 (same message and field)."""
    return InvalidInputError(str(exc), field=exc.field)


# cameras ---------------------------------------------------------------------------------
def _camera_row(row: sqlite3.Row) -> CameraRecord:
    cam = CameraModel.create(
        row["name"],
        json.loads(row["intrinsics"]),
        json.loads(row["distortion"]),
        int(row["width"]),
        int(row["height"]),
        json.loads(row["T_workspace_camera"]),
    )
    return CameraRecord(row["name"], row["workspace"], cam, float(row["updated_at"]))


def list_cameras(store: Store, workspace: str | None = None) -> tuple[CameraRecord, ...]:
    with store.read() as conn:
        if workspace is None:
            rows = conn.execute("SELECT * FROM cameras ORDER BY name").fetchall()
        else:
            rows = conn.execute(
                "SELECT * FROM cameras WHERE workspace = ? ORDER BY name", (workspace,)
            ).fetchall()
    return tuple(_camera_row(r) for r in rows)


def get_camera(store: Store, name: str) -> CameraRecord:
    with store.read() as conn:
        row = conn.execute("SELECT * FROM cameras WHERE name = ?", (name,)).fetchone()
    if row is None:
        raise NotFoundError(f"camera '{name}' does not exist", field="camera")
    return _camera_row(row)


def put_camera(
    store: Store,
    workspace: str,
    camera: CameraModel,
    clock: Callable[[], float] = time.time,
) -> tuple[CameraRecord, bool]:
    """Create or replace camera `camera.name`; returns (record, created)."""
    check_name(camera.name, "name")
    check_name(workspace, "workspace")
    now = clock()
    with store.transaction() as conn:
        _require_workspace(conn, workspace, "workspace")
        created = (
            conn.execute("SELECT 1 FROM cameras WHERE name = ?", (camera.name,)).fetchone() is None
        )
        conn.execute(
            "INSERT OR REPLACE INTO cameras (name, workspace, width, height, intrinsics,"
            " distortion, T_workspace_camera, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (
                camera.name,
                workspace,
                camera.width,
                camera.height,
                json.dumps(camera.K.tolist()),
                json.dumps(camera.dist.tolist()),
                json.dumps(camera.T_workspace_camera.tolist()),
                now,
            ),
        )
    return CameraRecord(camera.name, workspace, camera, now), created


def delete_camera(store: Store, name: str) -> None:
    with store.transaction() as conn:
        if conn.execute("DELETE FROM cameras WHERE name = ?", (name,)).rowcount == 0:
            raise NotFoundError(f"camera '{name}' does not exist", field="name")


# tag maps --------------------------------------------------------------------------------
def get_tag_map(store: Store, workspace: str) -> TagMap | None:
    """The workspace's tag map, or None when it has none (404 for an unknown workspace)."""
    with store.read() as conn:
        _require_workspace(conn, workspace, "name")
        rows = conn.execute(
            "SELECT tag_id, keypoint, tag_size_m, offset_m FROM tag_maps WHERE workspace = ?"
            " ORDER BY tag_id",
            (workspace,),
        ).fetchall()
    if not rows:
        return None
    return TagMap.create(
        {int(r["tag_id"]): r["keypoint"] for r in rows},
        float(rows[0]["tag_size_m"]),
        json.loads(rows[0]["offset_m"]),
    )


def put_tag_map(store: Store, workspace: str, tag_map: TagMap) -> TagMap:
    """Replace the workspace's whole tag map."""
    for tag_id, keypoint in tag_map.keypoints.items():
        check_name(keypoint, f"tags.{tag_id}")
    offset = json.dumps(tag_map.offset_m.tolist())
    with store.transaction() as conn:
        _require_workspace(conn, workspace, "name")
        conn.execute("DELETE FROM tag_maps WHERE workspace = ?", (workspace,))
        conn.executemany(
            "INSERT INTO tag_maps (workspace, tag_id, keypoint, tag_size_m, offset_m)"
            " VALUES (?, ?, ?, ?, ?)",
            [(workspace, i, k, tag_map.tag_size_m, offset) for i, k in tag_map.keypoints.items()],
        )
    return tag_map


def delete_tag_map(store: Store, workspace: str) -> None:
    with store.transaction() as conn:
        _require_workspace(conn, workspace, "name")
        conn.execute("DELETE FROM tag_maps WHERE workspace = ?", (workspace,))


# applying a capture ----------------------------------------------------------------------
def apply_keypoints(
    store: Store,
    workspace: str,
    keypoints: Mapping[str, np.ndarray],
    *,
    dry_run: bool = False,
    clock: Callable[[], float] = time.time,
) -> Applied:
    """Set the captured keypoints (source `apriltag`) of `workspace` in one transaction.

    Existing keypoints keep their place and orientation-free geometry is replaced; new ones
    are appended. The revision grows by one if anything moved, which marks every map fitted
    from this workspace stale. With dry_run the transaction is rolled back: the result says
    what would change and nothing is stored.
    """
    rows = {
        check_name(n, "keypoints"): check_position(list(p), f"keypoints.{n}")
        for n, p in keypoints.items()
    }
    if not rows:
        raise InvalidInputError("keypoints: the capture found none", field="image")
    now = clock()
    result: Applied | None = None
    try:
        with store.transaction() as conn:
            _require_workspace(conn, workspace, "name")
            old = {
                r["name"]: r
                for r in conn.execute("SELECT * FROM keypoints WHERE workspace = ?", (workspace,))
            }
            changes: list[KeypointChange] = []
            moved = False
            for name, pos in rows.items():
                prev = old.get(name)
                if prev is None:
                    conn.execute(
                        "INSERT INTO keypoints (workspace, name, x, y, z, qw, qx, qy, qz,"
                        " source, updated_at)"
                        " VALUES (?, ?, ?, ?, ?, NULL, NULL, NULL, NULL, 'apriltag', ?)",
                        (workspace, name, *pos, now),
                    )
                    changes.append(KeypointChange(name, pos, None, None, None))
                    moved = True
                    continue
                before = (float(prev["x"]), float(prev["y"]), float(prev["z"]))
                # A tag gives the position only: a stored orientation is kept.
                conn.execute(
                    "UPDATE keypoints SET x = ?, y = ?, z = ?, source = 'apriltag',"
                    " updated_at = ? WHERE workspace = ? AND name = ?",
                    (*pos, now, workspace, name),
                )
                dist = float(np.linalg.norm(np.subtract(pos, before)))
                moved = moved or before != pos
                changes.append(KeypointChange(name, pos, before, prev["source"], dist))
            conn.execute(
                "UPDATE workspaces SET revision = revision + ?, updated_at = ? WHERE name = ?",
                (int(moved), now, workspace),
            )
            revision = int(
                conn.execute(
                    "SELECT revision FROM workspaces WHERE name = ?", (workspace,)
                ).fetchone()[0]
            )
            stale = tuple(
                int(r["id"])
                for r in conn.execute(
                    "SELECT m.id FROM maps m JOIN workspaces p ON p.name = m.primary_ws"
                    " JOIN workspaces f ON f.name = m.follower_ws"
                    " WHERE (m.primary_ws = ? OR m.follower_ws = ?)"
                    " AND (p.revision != m.primary_revision OR f.revision != m.follower_revision)"
                    " ORDER BY m.id",
                    (workspace, workspace),
                )
            )
            result = Applied(tuple(changes), revision, stale)
            if dry_run:
                raise _DryRunError
    except _DryRunError:
        pass
    assert result is not None
    return result


class _DryRunError(Exception):
    """Rolls the dry-run transaction back (the store rolls back on any exception)."""


def _require_workspace(conn: sqlite3.Connection, workspace: str, field: str) -> None:
    if conn.execute("SELECT 1 FROM workspaces WHERE name = ?", (workspace,)).fetchone() is None:
        raise NotFoundError(f"workspace '{workspace}' does not exist", field=field)
