"""Reading an episode's MCAP file back, also one cut short by a crash.

`read_mcap` streams the records in order and stops cleanly at a truncated tail (what a
`kill -9` leaves: complete chunks, then possibly part of one). `recover` rewrites such a file
into a finished one (summary, indexes) holding every complete chunk. `load_episode` turns the
messages into per-arm arrays joined by tick (`seq`).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from server.errors import ServerError
from server.recording.channels import ARM_CHANNELS

try:  # the decompressor's error, raised by a cut chunk
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - mcap depends on zstandard
    ZstdError = ValueError  # type: ignore[misc,assignment]


@dataclass
class RawEpisode:
    """Everything readable in one MCAP file.

    messages: topic -> list of (log_time_ns, decoded JSON). complete: the file ends with its
    footer (it was closed by stop(), or recovered).
    """

    path: Path
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    schemas: dict[str, tuple[str, str, bytes]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, ()))


def read_mcap(path: Path) -> RawEpisode:
    """Read `path` up to its last complete record (raises ServerError if not MCAP at all)."""
    path = Path(path)
    out = RawEpisode(path=path)
    schemas: dict[int, Schema] = {}
    topics: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, record_size_limit=1 << 31)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    topics[record.id] = record
                    s = schemas.get(record.schema_id)
                    if s is not None:
                        out.schemas[record.topic] = (s.name, s.encoding, s.data)
                elif isinstance(record, Message):
                    ch = topics.get(record.channel_id)
                    if ch is None:
                        continue
                    out.messages.setdefault(ch.topic, []).append(
                        (record.log_time, json.loads(record.data))
                    )
                elif isinstance(record, Attachment):
                    out.attachments[record.name] = record.data
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    out.complete = True
        except (McapError, struct.error, ZstdError, ValueError, EOFError) as exc:
            if not schemas and not out.messages and not isinstance(exc, McapError):
                raise ServerError(f"recording: {path} is not an MCAP file ({exc})") from None
            # A truncated tail: everything before it was read.
    return out


def recover(path: Path) -> RawEpisode:
    """Finish an MCAP file cut short by a crash: rewrite what is readable with a summary
    (atomically, via a temporary file). Returns what was read. A complete file is left as is."""
    raw = read_mcap(path)
    if raw.complete:
        return raw
    tmp = Path(f"{path}.recovering")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="replica", library="replica (recovered)")
        schema_ids: dict[str, int] = {}
        channel_ids: dict[str, int] = {}
        for topic, (name, encoding, data) in raw.schemas.items():
            if name not in schema_ids:
                schema_ids[name] = w.register_schema(name, encoding, data)
            channel_ids[topic] = w.register_channel(topic, "json", schema_ids[name])
        for name, meta in raw.metadata.items():
            w.add_metadata(name, meta)
        for name, data in raw.attachments.items():
            w.add_attachment(0, 0, name, "application/json", data)
        merged = sorted(
            (
                (t, cid, msg)
                for topic, msgs in raw.messages.items()
                if (cid := channel_ids.get(topic)) is not None
                for t, msg in msgs
            ),
            key=lambda x: (x[0], x[1]),
        )
        for t, cid, msg in merged:
            w.add_message(cid, t, json.dumps(msg).encode(), t, int(msg.get("seq", 0)))
        w.add_metadata("recovered", {"reason": "the file was not finished (process killed?)"})
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    raw.complete = True
    return raw


@dataclass(frozen=True)
class ArmTrack:
    """One arm over an episode, one row per tick (NaN where a value was missing).

    q, qd, cmd (N, 6): joint positions [rad], velocities and commanded velocities [rad/s].
    gripper, gripper_cmd (N,): measured and commanded closure. tcp_p/target_p (N, 3) [m],
    tcp_q/target_q (N, 4) wxyz, in the arm's workspace frame. map_id: per tick. blend (N,).
    """

    q: np.ndarray
    qd: np.ndarray
    cmd: np.ndarray
    gripper: np.ndarray
    gripper_cmd: np.ndarray
    tcp_p: np.ndarray
    tcp_q: np.ndarray
    target_p: np.ndarray
    target_q: np.ndarray
    map_id: tuple[Any, ...]
    blend: np.ndarray


@dataclass(frozen=True)
class Episode:
    """An episode's ticks: seq (N,), t_s (N,) UNIX time of each tick, loop_time_s (N,),
    engaged (N,), the primary target (N, 3)/(N, 4) and its source, and every recorded arm."""

    seq: np.ndarray
    t_s: np.ndarray
    loop_time_s: np.ndarray
    engaged: np.ndarray
    primary_p: np.ndarray
    primary_q: np.ndarray
    arms: dict[str, ArmTrack]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    complete: bool

    @property
    def frames(self) -> int:
        return len(self.seq)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0


def _by_seq(raw: RawEpisode, topic: str) -> dict[int, dict[str, Any]]:
    return {int(m["seq"]): m for _, m in raw.messages.get(topic, ())}


def _rows(index: np.ndarray, msgs: dict[int, dict[str, Any]], get: Any, width: int) -> np.ndarray:
    out = np.full((len(index), width), np.nan)
    for i, s in enumerate(index):
        m = msgs.get(int(s))
        if m is None:
            continue
        v = get(m)
        if v is not None:
            out[i] = [np.nan if x is None else x for x in v]
    return out


def _pose_p(m: dict[str, Any]) -> list[float] | None:
    pose = m.get("pose")
    return None if pose is None else [pose["position"][k] for k in "xyz"]


def _pose_q(m: dict[str, Any]) -> list[float] | None:
    pose = m.get("pose")
    return None if pose is None else [pose["orientation"][k] for k in "wxyz"]


def robots_of(raw: RawEpisode) -> tuple[str, ...]:
    """The arms recorded in `raw` (from its channel names)."""
    names = []
    for topic in raw.schemas:
        parts = topic.strip("/").split("/")
        if len(parts) == 2 and parts[1] == "joint_states" and parts[0] not in names:
            names.append(parts[0])
    return tuple(names)


def load_episode(path: Path) -> Episode:
    """The episode in `path` as arrays (a truncated file is read up to its last chunk)."""
    raw = read_mcap(path)
    loop = raw.messages.get("/loop", [])
    if not loop:
        raise ServerError(f"recording: {path} holds no ticks")
    seq = np.array([int(m["seq"]) for _, m in loop])
    t_s = np.array([t for t, _ in loop], dtype=float) * 1e-9
    order = np.argsort(seq, kind="stable")
    seq, t_s = seq[order], t_s[order]
    loop_msgs = [loop[i][1] for i in order]
    prim = _by_seq(raw, "/primary_target")
    arms: dict[str, ArmTrack] = {}
    for robot in robots_of(raw):
        m = {suffix: _by_seq(raw, f"/{robot}/{suffix}") for suffix in ARM_CHANNELS}
        maps = m["map"]
        arms[robot] = ArmTrack(
            q=_rows(seq, m["joint_states"], lambda x: x.get("position"), 6),
            qd=_rows(seq, m["joint_states"], lambda x: x.get("velocity"), 6),
            cmd=_rows(seq, m["joint_command"], lambda x: x.get("velocity"), 6),
            gripper=_rows(seq, m["gripper"], lambda x: [x.get("state")], 1)[:, 0],
            gripper_cmd=_rows(seq, m["gripper"], lambda x: [x.get("command")], 1)[:, 0],
            tcp_p=_rows(seq, m["tcp_pose"], _pose_p, 3),
            tcp_q=_rows(seq, m["tcp_pose"], _pose_q, 4),
            target_p=_rows(seq, m["target_pose"], _pose_p, 3),
            target_q=_rows(seq, m["target_pose"], _pose_q, 4),
            map_id=tuple(maps.get(int(s), {}).get("map_id") for s in seq),
            blend=_rows(seq, maps, lambda x: [x.get("blend")], 1)[:, 0],
        )
    return Episode(
        seq=seq,
        t_s=t_s,
        loop_time_s=np.array([m.get("loop_time_s") or 0.0 for m in loop_msgs]),
        engaged=np.array([bool(m.get("engaged")) for m in loop_msgs]),
        primary_p=_rows(seq, prim, _pose_p, 3),
        primary_q=_rows(seq, prim, _pose_q, 4),
        arms=arms,
        metadata=raw.metadata,
        attachments=raw.attachments,
        complete=raw.complete,
    )
