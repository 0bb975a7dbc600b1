"""The recording service wired to the server's store, maps and runtime (no work at import)."""

from __future__ import annotations

import dataclasses
from typing import Any

from server.recording.service import RecordingService
from server.recording.source import LoopSource


def build_recordings(settings: Any, store: Any, maps: Any, runtime: Any) -> RecordingService:
    """Episodes go to `data_dir/recordings`; the source is the running loop (None without)."""

    def source() -> LoopSource | None:
        return None if runtime.loop is None else LoopSource(runtime.loop)

    def robots() -> tuple[str, ...]:
        return () if runtime.cell is None else tuple(runtime.cell.names)

    def map_lookup(map_id: Any) -> dict[str, Any]:
        record = maps.get(int(map_id))
        fitted = maps.get_map(int(map_id))
        return {
            "record": dataclasses.asdict(record),
            "map": fitted.to_dict() if hasattr(fitted, "to_dict") else None,
        }

    return RecordingService(
        store,
        settings.data_dir / "recordings",
        source=source,
        cell=lambda: runtime.cell,
        robots=robots,
        rate_hz=settings.control.rate_hz,
        map_lookup=map_lookup,
    )
