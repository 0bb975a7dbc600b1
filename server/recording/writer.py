"""`EpisodeWriter`: one episode's MCAP file, written by a process of its own as the loop runs.

Three stages, none on the loop's path:

1. the loop's thread: one O(1) append to a bounded queue per tick (a full queue counts a
   drop; a gap in the snapshots' `seq` counts the ticks the source lost);
2. a feeder thread of this process packs each snapshot into plain values, in the gaps between
   ticks (`StateSource.yield_to_producer`), and pipes them in batches (every 20 ms) to
3. the writer process (`server/recording/writer_proc.py`), which encodes the channels
   and writes the file. Encoding 20+ JSON messages per tick is Python work that would
   otherwise compete with the loop for the GIL; there it runs on the other core.

Crash behaviour: the writer closes a chunk every `chunk_s` (a complete, compressed MCAP
record handed to the OS). If this process is killed, the writer sees its pipe close and
finishes the file (only the last <= 20 ms batch is lost). If the writer is killed too, the
file ends after its last chunk (chunk_s, plus what had not reached the writer) and reads
back (`reader.read_mcap`; `reader.recover` finishes it).
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.errors import ServerError
from server.recording.channels import pack
from server.recording.framing import send_frame
from server.recording.source import StateSource

log = logging.getLogger(__name__)

#: Longest stretch of data a kill -9 of both processes may lose [s].
CHUNK_S = 0.25
#: Snapshots the queue holds (8 s at 500 Hz) before it drops.
QUEUE_SIZE = 4000
#: How often the feeder hands a batch to the writer process [s].
BATCH_S = 0.02
#: Snapshots packed between two yields to the loop (~30 us each on a slow core).
YIELD_EVERY = 8


@dataclass(frozen=True)
class WriterStats:
    """frames: ticks handed to the writer. dropped: snapshots lost (queue full or gaps in
    seq). bytes: file size so far. first_seq/last_seq: of those ticks (0 before any).
    duration_s: last - first tick stamp. error: why the writer failed, or None."""

    frames: int
    dropped: int
    bytes: int
    first_seq: int
    last_seq: int
    duration_s: float
    error: str | None


def spawn_writer() -> subprocess.Popen[bytes]:
    """A writer process, waiting for its episode (close its stdin to end it unused)."""
    return subprocess.Popen(
        # As a script, not `-m`: it then imports only its siblings and mcap, not the `server`
        # package (settings, mapping), and starts in a third of the time.
        [sys.executable, str(Path(__file__).with_name("writer_proc.py"))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )


def end_spare(proc: subprocess.Popen[bytes] | None) -> None:
    """End a writer process that got no episode."""
    if proc is None:
        return
    try:
        if proc.stdin is not None:
            proc.stdin.close()
        proc.wait(10)
    except (OSError, subprocess.TimeoutExpired):
        proc.kill()
        proc.wait()


class EpisodeWriter:
    """Records `robots` from `source` into the MCAP file `path` until `stop()`.

    metadata: str -> str, the "episode" metadata record. attachments: name -> JSON-able
    object written first (e.g. "cell.json"). map_lookup(map_id) -> JSON-able description of
    a map (or None), called on the feeder thread for every map id seen; it is attached as
    "maps/<id>.json". process: a writer process from `spawn_writer()` started beforehand
    (a fresh Python takes ~0.5-1 s to start on a busy machine: the first chunk would wait).
    """

    def __init__(
        self,
        path: Path,
        source: StateSource,
        robots: tuple[str, ...],
        *,
        metadata: Mapping[str, str] | None = None,
        attachments: Mapping[str, Any] | None = None,
        map_lookup: Callable[[Any], Any] | None = None,
        chunk_s: float = CHUNK_S,
        queue_size: int = QUEUE_SIZE,
        process: subprocess.Popen[bytes] | None = None,
    ) -> None:
        self.path = Path(path)
        self._spare = process
        self.robots = tuple(robots)
        self._source = source
        self._metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self._attachments = {
            name: json.dumps(obj, default=_jsonable).encode()
            for name, obj in (attachments or {}).items()
        }
        self._map_lookup = map_lookup
        self.chunk_s = float(chunk_s)
        self._max = int(queue_size)
        self._queue: deque[Any] = deque()
        self._queue_drops = 0
        self._gaps = 0
        self._frames = 0
        self._first_seq = 0
        self._last_seq = 0
        self._first_stamp = 0.0
        self._last_stamp = 0.0
        self._maps_seen: set[Any] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self._error: str | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._result: dict[str, Any] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> EpisodeWriter:
        if self.path.exists():
            raise ServerError(f"recording: file {self.path} exists already")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._proc = self._spare if self._spare is not None else spawn_writer()
        self._spare = None
        assert self._proc.stdin is not None
        send_frame(
            self._proc.stdin,
            {
                "path": str(self.path),
                "robots": self.robots,
                "metadata": self._metadata,
                "attachments": self._attachments,
                "chunk_s": self.chunk_s,
                "clock_offset_s": time.time() - time.monotonic(),
            },
        )
        self._proc.stdin.flush()
        self._unsubscribe = self._source.subscribe(self._on_snapshot)
        self._thread = threading.Thread(target=self._run, name="replica-recorder", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 60.0) -> WriterStats:
        """Stop taking snapshots, hand over what is queued, let the writer finish (summary,
        fsync) and return the final counts."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        proc = self._proc
        if proc is not None:
            try:
                assert proc.stdin is not None
                if not proc.stdin.closed:
                    send_frame(proc.stdin, ("end", self._end_metadata()))
                    proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
            proc.stdin = None  # closed: communicate() must not touch it
            try:
                out, _ = proc.communicate(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
                self._error = self._error or "recording: the writer did not finish in time"
            if proc.returncode != 0:
                self._error = self._error or (
                    f"recording: the writer process failed (exit code {proc.returncode})"
                )
            try:
                self._result = json.loads(out.decode() or "{}")
            except ValueError:
                self._result = {}
            self._proc = None
        return self.stats()

    def stats(self) -> WriterStats:
        try:
            size = self.path.stat().st_size
        except OSError:
            size = 0
        return WriterStats(
            frames=self._frames,
            dropped=self._queue_drops + self._gaps,
            bytes=size,
            first_seq=self._first_seq,
            last_seq=self._last_seq,
            duration_s=max(0.0, self._last_stamp - self._first_stamp),
            error=self._error or self._result.get("error"),
        )

    def process_cpu_s(self) -> float:
        """CPU time the writer process used so far [s] (NaN once it ended)."""
        import psutil

        proc = self._proc
        try:
            t = psutil.Process(proc.pid).cpu_times() if proc is not None else None
        except psutil.Error:
            t = None
        return float("nan") if t is None else float(t.user + t.system)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ the loop's side
    def _on_snapshot(self, snap: Any) -> None:
        # On the loop's thread: O(1), no lock, never blocks.
        if len(self._queue) >= self._max:
            self._queue_drops += 1
        else:
            self._queue.append(snap)

    # ------------------------------------------------------------------ the feeder
    def _run(self) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        pipe = self._proc.stdin
        try:
            while True:
                stopping = self._stop.is_set()
                batch = []
                while self._queue:
                    if len(batch) % YIELD_EVERY == 0:
                        self._source.yield_to_producer()
                    batch.append(self._pack(self._queue.popleft()))
                if batch:
                    send_frame(pipe, ("ticks", batch))
                    pipe.flush()
                if stopping and not self._queue:
                    return
                self._stop.wait(BATCH_S)
        except (BrokenPipeError, OSError, ValueError) as exc:
            self._error = f"recording: the writer process went away ({exc})"
            log.error("%s", self._error)
            if self._unsubscribe is not None:
                self._unsubscribe()
                self._unsubscribe = None

    def _pack(self, snap: Any) -> Any:
        seq = int(snap.seq)
        if self._frames and seq > self._last_seq + 1:
            self._gaps += seq - self._last_seq - 1
        if not self._frames:
            self._first_seq, self._first_stamp = seq, float(snap.stamp_s)
        self._last_seq, self._last_stamp = seq, float(snap.stamp_s)
        self._frames += 1
        if self._map_lookup is not None:
            for robot in self.robots:
                rs = snap.robots.get(robot)
                map_id = None if rs is None else rs.map_id
                if map_id is not None and map_id not in self._maps_seen:
                    self._maps_seen.add(map_id)
                    self._attach_map(map_id)
        return pack(snap, self.robots)

    def _attach_map(self, map_id: Any) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        try:
            desc = self._map_lookup(map_id) if self._map_lookup else None
        except Exception as exc:  # a map deleted meanwhile must not stop the recording
            desc = {"map_id": map_id, "error": str(exc)}
        if desc is not None:
            data = json.dumps(desc, default=_jsonable).encode()
            send_frame(self._proc.stdin, ("attach", f"maps/{map_id}.json", data))

    def _end_metadata(self) -> dict[str, str]:
        s = self.stats()
        return {
            "frames": str(s.frames),
            "dropped": str(s.dropped),
            "first_seq": str(s.first_seq),
            "last_seq": str(s.last_seq),
            "duration_s": f"{s.duration_s:.6f}",
        }


def _jsonable(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    return str(obj)


def close_quietly(writer: EpisodeWriter | None) -> None:
    if writer is not None:
        try:
            writer.stop()
        except Exception:
            log.exception("stopping the recorder failed")


__all__ = ["CHUNK_S", "QUEUE_SIZE", "EpisodeWriter", "WriterStats", "end_spare", "spawn_writer"]
