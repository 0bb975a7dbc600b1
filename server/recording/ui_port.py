"""The UI's record button on the recording service (`web.record_panel.RecordPort`)."""

from __future__ import annotations

from typing import Any

from server.recording.service import Recording, RecordingService


def _view(rec: Recording) -> Any:
    from web.record_panel import EpisodeView

    return EpisodeView(
        id=rec.id,
        name=rec.name,
        status=rec.status.value,
        frames=rec.frames,
        dropped=rec.dropped,
        duration_s=rec.duration_s,
    )


class RecordAdapter:
    """The REST `/recordings` path, for the operator UI."""

    def __init__(self, service: RecordingService) -> None:
        self._service = service

    def start(self, name: str, task: str) -> Any:
        return _view(self._service.start(name, task))

    def stop(self, rec_id: int) -> Any:
        return _view(self._service.stop(rec_id))

    def keep(self, rec_id: int) -> Any:
        return _view(self._service.keep(rec_id))

    def discard(self, rec_id: int) -> Any:
        return _view(self._service.discard(rec_id))

    def get(self, rec_id: int) -> Any:
        return _view(self._service.get(rec_id))

    def active(self) -> Any:
        rec = self._service.active()
        return None if rec is None else _view(rec)
