"""The writer process of an episode: `python server/recording/writer_proc.py`.

Reads frames from stdin (see `framing`): first the episode's setup (with the file's path;
an empty stdin ends it unused), then
("ticks", [packed snapshot, ...]), ("attach", name, bytes) and finally ("end", metadata).
Closes an MCAP chunk every `chunk_s`; at the end of stdin (also when the server was killed)
writes the summary, fsyncs and prints its counts as one JSON line.
"""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

from mcap.writer import CompressionType, Writer

if __package__:  # imported as server.recording.writer_proc (tests, tools)
    from server.recording.channels import SnapshotEncoder, schema_bytes, topics
    from server.recording.framing import read_frame
else:  # run as a script (see EpisodeWriter.start): siblings only, a fast start
    from channels import SnapshotEncoder, schema_bytes, topics  # type: ignore[no-redef]
    from framing import read_frame  # type: ignore[no-redef]

PROFILE = "replica"


def _ignore_signals() -> None:
    # Ctrl-C in a terminal reaches the whole process group: the server stops the recording
    # itself; this process must not die before the file is finished.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: Nice value the writer asks for: above ordinary work (a busy machine must not starve it into
#: dropping ticks), below the control loop's thread (-10), which it must never delay.
WRITER_NICE = -5


def _raise_priority() -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, WRITER_NICE)
    except (PermissionError, OSError):
        return False  # needs root or CAP_SYS_NICE; the writer keeps the default
    return True


def main() -> int:
    _ignore_signals()
    raised = _raise_priority()
    stdin = sys.stdin.buffer
    setup = read_frame(stdin)
    if not isinstance(setup, dict):
        return 0  # a spare that was not needed
    path = setup["path"]
    robots = tuple(setup["robots"])
    chunk_s = float(setup["chunk_s"])
    encoder = SnapshotEncoder(robots, float(setup["clock_offset_s"]))
    frames = 0
    with open(path, "xb") as f:
        w = Writer(f, chunk_size=1 << 30, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="replica")
        schema_ids: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic, schema in topics(robots).items():
            if schema not in schema_ids:
                schema_ids[schema] = w.register_schema(schema, "jsonschema", schema_bytes(schema))
            channels[topic] = w.register_channel(topic, "json", schema_ids[schema])
        now_ns = time.time_ns()
        if setup["metadata"]:
            w.add_metadata("episode", dict(setup["metadata"]))
        for name, data in setup["attachments"].items():
            w.add_attachment(now_ns, now_ns, name, "application/json", data)
        w.flush()
        last_flush = time.monotonic()
        end: dict[str, str] | None = None
        while True:
            frame: Any = read_frame(stdin)
            if frame is None:
                break
            kind = frame[0]
            if kind == "ticks":
                for packed in frame[1]:
                    seq = packed[0]
                    for msg in encoder.encode(packed):
                        w.add_message(
                            channels[msg.topic], msg.log_time_ns, msg.data, msg.log_time_ns, seq
                        )
                    frames += 1
            elif kind == "attach":
                t = time.time_ns()
                w.add_attachment(t, t, frame[1], "application/json", frame[2])
            elif kind == "end":
                end = dict(frame[1])
                break
            now = time.monotonic()
            if now - last_flush >= chunk_s:
                w.flush()  # closes the chunk and hands it to the OS
                last_flush = now
        w.add_metadata(
            "episode_end",
            end or {"frames": str(frames), "note": "the server went away before stop"},
        )
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    print(
        json.dumps(
            {"frames": frames, "finished_by": "stop" if end else "eof", "priority_raised": raised}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
