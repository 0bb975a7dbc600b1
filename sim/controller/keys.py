"""The controller's Zenoh key space, `replica/<cell>/...` (every key and payload is described
in docs/controller.md), and the binary target payload."""

from __future__ import annotations

import contextlib
import math
import re
import struct
from dataclasses import dataclass

import numpy as np

from sim.errors import SimError

TARGET_FORMAT = "<Qd3d4d"
"""Target payload: seq (uint64), stamp_s (float64, the sender's time.time()), position (3
float64) [m], wxyz (4 float64); little endian, 72 bytes."""
TARGET_BYTES = struct.calcsize(TARGET_FORMAT)
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_key_name(value: str, what: str) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise SimError(f"{what}: {value!r} must be letters, digits, '_' or '-'")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one cell (`cell`: the `<cell>` part)."""

    cell: str

    def __post_init__(self) -> None:
        check_key_name(self.cell, "cell key")

    @property
    def root(self) -> str:
        return f"replica/{self.cell}"

    @property
    def target(self) -> str:
        return f"{self.root}/target"

    @property
    def heartbeat(self) -> str:
        return f"{self.root}/server/heartbeat"

    def command(self, controller: str = "*") -> str:
        return f"{self.root}/controller/{controller}/command"

    def state(self, controller: str = "*") -> str:
        return f"{self.root}/controller/{controller}/state"

    def state_slow(self, controller: str = "*") -> str:
        return f"{self.root}/controller/{controller}/state/slow"

    def alive_controller(self, controller: str = "*") -> str:
        return f"{self.root}/alive/controller/{controller}"

    def alive_server(self, server: str = "*") -> str:
        return f"{self.root}/alive/server/{server}"

    def controller_of(self, key: str) -> str | None:
        """The controller id in a controller key (`.../controller/<id>/...`) or alive key."""
        parts = str(key).split("/")
        for marker in ("controller",):
            if marker in parts:
                i = parts.index(marker)
                if i + 1 < len(parts):
                    return parts[i + 1]
        return None


def close_session(session: object, declared: list[object]) -> None:
    """Undeclare `declared` (newest first), then close `session`; never raises (shutdown
    paths must run to the end). Empties `declared`."""
    for d in reversed(declared):
        with contextlib.suppress(Exception):
            d.undeclare()  # type: ignore[attr-defined]
    declared.clear()
    if session is not None:
        with contextlib.suppress(Exception):
            session.close()  # type: ignore[attr-defined]


def encode_target(seq: int, stamp_s: float, position: np.ndarray, wxyz: np.ndarray) -> bytes:
    p = [float(v) for v in position]
    q = [float(v) for v in wxyz]
    return struct.pack(TARGET_FORMAT, int(seq), float(stamp_s), *p, *q)


def decode_target(payload: bytes) -> tuple[int, float, np.ndarray, np.ndarray]:
    if len(payload) != TARGET_BYTES:
        raise SimError(f"target payload: {len(payload)} bytes, expected {TARGET_BYTES}")
    values = struct.unpack(TARGET_FORMAT, payload)
    stamp = values[1]
    return (
        int(values[0]),
        stamp if math.isfinite(stamp) else math.nan,
        np.array(values[2:5]),
        np.array(values[5:9]),
    )
