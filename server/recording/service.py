"""`RecordingService`: the episode registry (SQLite) and the one episode being recorded.

    start --> recording --stop--> stopped --keep--> kept
                  |                  \\--discard--> discarded (file deleted)
                  \\--discard--> discarded (stopped, file deleted)
    a server killed mid-episode: on the next start the episode is `stopped`, `interrupted`,
    its file finished by `reader.recover` (keep or discard it like any other).

One episode at a time; each has its own file, so a discarded take never reaches the next.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from server.errors import ConflictError, InvalidInputError, NotFoundError
from server.recording.source import StateSource
from server.recording.writer import EpisodeWriter, end_spare, spawn_writer
from server.store import Store
from server.validation import check_name

log = logging.getLogger(__name__)
MAX_TASK_CHARS = 1000


class Status(StrEnum):
    """Where an episode stands."""

    RECORDING = "recording"
    STOPPED = "stopped"
    KEPT = "kept"
    DISCARDED = "discarded"


@dataclass(frozen=True)
class Recording:
    """One episode as registered. file: its MCAP path (absent once discarded). frames,
    dropped, bytes, duration_s: live while recording, final after. interrupted: the server
    stopped without stopping it (the file was recovered)."""

    id: int
    name: str
    task: str
    robots: tuple[str, ...]
    status: Status
    interrupted: bool
    file: Path
    rate_hz: float
    frames: int
    dropped: int
    bytes: int
    duration_s: float
    error: str | None
    started_at: float
    stopped_at: float | None


def cell_to_dict(cell: Any) -> dict[str, Any]:
    """The cell as JSON (its own `to_dict` when it has one)."""
    if cell is None:
        return {}
    if hasattr(cell, "to_dict"):
        return cell.to_dict()
    return {
        "arms": [
            {
                "name": a.name,
                "role": a.role,
                "T_world_base": a.T_world_base.tolist(),
                "T_world_workspace": a.T_world_workspace.tolist(),
                "keypoints": {k: v.tolist() for k, v in a.keypoints.items()},
                "joint_names": list(a.joint_names),
                "home_q": a.home_q.tolist(),
                "model": a.model,  # what a replay on a real arm checks it against
            }
            for a in cell.arms
        ]
    }


class RecordingService:
    """Starts, stops and keeps episodes of what `source()` streams.

    source(): the state source to record from, or None when no loop runs. cell(): the cell
    (attached to each file). map_lookup(map_id): JSON-able description of a map.
    """

    def __init__(
        self,
        store: Store,
        folder: Path,
        *,
        source: Callable[[], StateSource | None],
        cell: Callable[[], Any],
        robots: Callable[[], tuple[str, ...]],
        rate_hz: float,
        map_lookup: Callable[[Any], Any] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._store = store
        self.folder = Path(folder)
        self._source = source
        self._cell = cell
        self._robots = robots
        self.rate_hz = float(rate_hz)
        self._map_lookup = map_lookup
        self._clock = clock
        self._lock = threading.RLock()
        self._active: tuple[int, EpisodeWriter] | None = None
        self._spare: Any = None  # a writer process started ahead of the next episode

    # lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Finish the episodes a killed server left `recording` (their files recovered)."""
        from server.recording.reader import recover

        self.folder.mkdir(parents=True, exist_ok=True)
        if self._source() is not None:
            self.prepare()
        with self._store.read() as conn:
            rows = conn.execute("SELECT id, file FROM recordings WHERE status = 'recording'")
            left = [(int(r["id"]), r["file"]) for r in rows]
        for rec_id, file in left:
            path = self.folder / file
            frames, duration, error = 0, 0.0, None
            try:
                raw = recover(path)
                loop = raw.messages.get("/loop", [])
                frames = len(loop)
                if len(loop) > 1:
                    duration = (loop[-1][0] - loop[0][0]) * 1e-9
            except Exception as exc:
                error = f"recording: the interrupted file could not be recovered: {exc}"
                log.warning("%s", error)
            size = path.stat().st_size if path.exists() else 0
            with self._store.transaction() as conn:
                conn.execute(
                    "UPDATE recordings SET status = 'stopped', interrupted = 1, frames = ?,"
                    " bytes = ?, duration_s = ?, error = ?, stopped_at = ? WHERE id = ?",
                    (frames, size, duration, error, self._clock(), rec_id),
                )

    def close(self) -> None:
        """Stop the active episode (on shutdown)."""
        with self._lock:
            if self._active is not None:
                self.stop(self._active[0])
            end_spare(self._spare)
            self._spare = None

    def prepare(self) -> None:
        """Start the next episode's writer process now, so that it is ready at start()."""
        with self._lock:
            if self._spare is None or self._spare.poll() is not None:
                self._spare = spawn_writer()

    # reads -------------------------------------------------------------------------------
    def list(self) -> list[Recording]:
        with self._store.read() as conn:
            rows = conn.execute("SELECT * FROM recordings ORDER BY id").fetchall()
        return [self._live(self._row(r)) for r in rows]

    def get(self, rec_id: int) -> Recording:
        with self._store.read() as conn:
            row = conn.execute("SELECT * FROM recordings WHERE id = ?", (rec_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"recording {rec_id} does not exist", field="id")
        return self._live(self._row(row))

    def active(self) -> Recording | None:
        with self._lock:
            return None if self._active is None else self.get(self._active[0])

    def mcap_path(self, rec_id: int) -> Path:
        rec = self.get(rec_id)
        if rec.status is Status.RECORDING:
            raise ConflictError(
                f"recording {rec_id} is still recording: stop it first", code="recording_active"
            )
        if rec.status is Status.DISCARDED or not rec.file.exists():
            raise NotFoundError(f"recording {rec_id} has no file (discarded)", field="id")
        return rec.file

    # commands ----------------------------------------------------------------------------
    def start(self, name: str, task: str = "", robots: Any = None) -> Recording:
        name = check_name(name, "name")
        if not isinstance(task, str) or len(task) > MAX_TASK_CHARS:
            raise InvalidInputError(
                f"task: must be text of at most {MAX_TASK_CHARS} characters", field="task"
            )
        known = tuple(self._robots())
        if robots is None:
            chosen = known
        else:
            if not isinstance(robots, (list, tuple)) or not robots:
                raise InvalidInputError("robots: must be a non-empty list of names", field="robots")
            chosen = tuple(check_name(r, "robots") for r in robots)
            unknown = [r for r in chosen if r not in known]
            if unknown:
                raise NotFoundError(
                    f"robots: {unknown} are not arms of the cell {list(known)}", field="robots"
                )
            if len(set(chosen)) != len(chosen):
                raise InvalidInputError("robots: a robot is named twice", field="robots")
        with self._lock:
            if self._active is not None:
                raise ConflictError(
                    f"recording {self._active[0]} is running: stop it first",
                    code="recording_active",
                )
            source = self._source()
            if source is None:
                raise ConflictError(
                    "no control loop runs: nothing to record (start replica serve with the loop)",
                    code="no_loop",
                )
            now = self._clock()
            with self._store.transaction() as conn:
                cur = conn.execute(
                    "INSERT INTO recordings (name, task, robots, status, file, rate_hz,"
                    " started_at) VALUES (?, ?, ?, 'recording', '', ?, ?)",
                    (name, task, json.dumps(list(chosen)), self.rate_hz, now),
                )
                rec_id = int(cur.lastrowid or 0)
                file = f"{rec_id:06d}-{name}.mcap"
                conn.execute("UPDATE recordings SET file = ? WHERE id = ?", (file, rec_id))
            writer = EpisodeWriter(
                self.folder / file,
                source,
                chosen,
                metadata={
                    "id": rec_id,
                    "name": name,
                    "task": task,
                    "robots": json.dumps(list(chosen)),
                    "rate_hz": self.rate_hz,
                    "started_at": now,
                },
                attachments={"cell.json": cell_to_dict(self._cell())},
                map_lookup=self._map_lookup,
                process=self._spare
                if self._spare is not None and self._spare.poll() is None
                else None,
            )
            self._spare = None
            try:
                writer.start()
            except Exception:
                with self._store.transaction() as conn:
                    conn.execute("DELETE FROM recordings WHERE id = ?", (rec_id,))
                raise
            self._active = (rec_id, writer)
            self.prepare()
            return self.get(rec_id)

    def stop(self, rec_id: int) -> Recording:
        with self._lock:
            rec = self.get(rec_id)
            if self._active is None or self._active[0] != rec_id:
                raise ConflictError(
                    f"recording {rec_id} is not recording (it is {rec.status.value})",
                    code="not_recording",
                )
            writer = self._active[1]
            self._active = None
            stats = writer.stop()
            with self._store.transaction() as conn:
                conn.execute(
                    "UPDATE recordings SET status = 'stopped', frames = ?, dropped = ?, bytes = ?,"
                    " duration_s = ?, error = ?, stopped_at = ? WHERE id = ?",
                    (
                        stats.frames,
                        stats.dropped,
                        stats.bytes,
                        stats.duration_s,
                        stats.error,
                        self._clock(),
                        rec_id,
                    ),
                )
            return self.get(rec_id)

    def keep(self, rec_id: int) -> Recording:
        with self._lock:
            rec = self.get(rec_id)
            if rec.status in (Status.RECORDING, Status.DISCARDED):
                raise ConflictError(
                    f"recording {rec_id} is {rec.status.value}: only a stopped episode is kept",
                    code="not_stopped",
                )
            self._set_status(rec_id, Status.KEPT)
            return self.get(rec_id)

    def discard(self, rec_id: int) -> Recording:
        """Throw the take away (stopping it first if it runs); its file is deleted."""
        with self._lock:
            rec = self.get(rec_id)
            if rec.status is Status.RECORDING:
                rec = self.stop(rec_id)
            rec.file.unlink(missing_ok=True)
            self._set_status(rec_id, Status.DISCARDED)
            return self.get(rec_id)

    def delete(self, rec_id: int) -> None:
        with self._lock:
            rec = self.get(rec_id)
            if rec.status is Status.RECORDING:
                rec = self.stop(rec_id)
            rec.file.unlink(missing_ok=True)
            with self._store.transaction() as conn:
                conn.execute("DELETE FROM recordings WHERE id = ?", (rec_id,))

    # internals ---------------------------------------------------------------------------
    def _set_status(self, rec_id: int, status: Status) -> None:
        with self._store.transaction() as conn:
            conn.execute("UPDATE recordings SET status = ? WHERE id = ?", (status.value, rec_id))

    def _row(self, r: Any) -> Recording:
        return Recording(
            id=int(r["id"]),
            name=r["name"],
            task=r["task"],
            robots=tuple(json.loads(r["robots"])),
            status=Status(r["status"]),
            interrupted=bool(r["interrupted"]),
            file=self.folder / r["file"],
            rate_hz=float(r["rate_hz"]),
            frames=int(r["frames"]),
            dropped=int(r["dropped"]),
            bytes=int(r["bytes"]),
            duration_s=float(r["duration_s"]),
            error=r["error"],
            started_at=float(r["started_at"]),
            stopped_at=None if r["stopped_at"] is None else float(r["stopped_at"]),
        )

    def _live(self, rec: Recording) -> Recording:
        active = self._active
        if rec.status is not Status.RECORDING or active is None or active[0] != rec.id:
            return rec
        s = active[1].stats()
        from dataclasses import replace

        return replace(
            rec,
            frames=s.frames,
            dropped=s.dropped,
            bytes=s.bytes,
            duration_s=s.duration_s,
            error=s.error,
        )
