"""Length-prefixed pickle frames between the server and its writer process (stdlib only:
the writer process imports this file as a sibling, without the `server` package)."""

from __future__ import annotations

import pickle
import struct
from typing import Any

_FRAME = struct.Struct("<I")


def send_frame(stream: Any, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_FRAME.pack(len(data)) + data)


def read_frame(stream: Any) -> Any:
    """The next object, or None at the end of the stream (also a cut one)."""
    head = stream.read(_FRAME.size)
    if len(head) < _FRAME.size:
        return None
    (n,) = _FRAME.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)
