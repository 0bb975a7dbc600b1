"""The operator UI's recording panel: a record button with a timer, then keep or discard.

    idle --Record--> recording (timer, frames, drops) --Stop--> stopped --Keep/Discard--> idle

One recorder for the whole server: every tab shows the same episode. It acts through a
`RecordPort` (the REST `/recordings` path, adapted in `server/ui_wiring.py`), so `web`
never imports `server`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from mapping.errors import ReplicaError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EpisodeView:
    """What the panel shows of an episode: status "recording" | "stopped" | "kept" |
    "discarded"; frames and dropped ticks; duration_s recorded so far."""

    id: int
    name: str
    status: str
    frames: int
    dropped: int
    duration_s: float


@runtime_checkable
class RecordPort(Protocol):
    """Start, stop and decide episodes (the REST `/recordings` path)."""

    def start(self, name: str, task: str) -> EpisodeView: ...

    def stop(self, rec_id: int) -> EpisodeView: ...

    def keep(self, rec_id: int) -> EpisodeView: ...

    def discard(self, rec_id: int) -> EpisodeView: ...

    def get(self, rec_id: int) -> EpisodeView: ...

    def active(self) -> EpisodeView | None:
        """The episode being recorded, if any (also one started over REST)."""
        ...


def timer_text(view: EpisodeView | None, elapsed_s: float | None = None) -> str:
    """The panel's status line for `view` (elapsed_s: the live timer while recording)."""
    if view is None:
        return "_not recording_"
    secs = view.duration_s if elapsed_s is None else elapsed_s
    m, s = divmod(max(0.0, secs), 60.0)
    clock = f"{int(m):02d}:{s:04.1f}"
    drops = f" · **{view.dropped} dropped**" if view.dropped else " · 0 dropped"
    if view.status == "recording":
        return f"● **REC {clock}** · {view.frames} frames{drops}"
    if view.status == "stopped":
        return f"■ {view.name}: {clock}, {view.frames} frames{drops} — keep or discard?"
    return f"{view.name}: {view.status} ({clock}, {view.frames} frames)"


@dataclass
class _Widgets:
    name: Any
    task: Any
    record: Any
    keep: Any
    discard: Any
    status: Any


class RecordPanel:
    """The recording folder of every tab; `refresh()` (a few times a second) updates them."""

    def __init__(self, port: RecordPort, notify: Any = None) -> None:
        self.port = port
        self._notify = notify  # notify(client_id, title, body)
        self._lock = threading.RLock()
        self._tabs: dict[int, _Widgets] = {}
        self._view: EpisodeView | None = None  # the current or last (undecided) episode
        self._started_s: float | None = None

    # ------------------------------------------------------------------ building
    def build(self, client: Any) -> None:
        gui = client.gui
        cid = client.client_id
        with gui.add_folder("Record"):
            w = _Widgets(
                name=gui.add_text("Episode", initial_value="episode"),
                task=gui.add_text("Task", initial_value="teleoperation"),
                record=gui.add_button("Record", color="red", hint="Record every loop tick"),
                keep=gui.add_button("Keep", color="green", disabled=True),
                discard=gui.add_button("Discard", disabled=True),
                status=gui.add_markdown(timer_text(None)),
            )
        w.record.on_click(lambda _e: self._toggle(cid))
        w.keep.on_click(lambda _e: self._decide(cid, keep=True))
        w.discard.on_click(lambda _e: self._decide(cid, keep=False))
        with self._lock:
            self._tabs[cid] = w
        self._show(w)

    def forget(self, client_id: int) -> None:
        with self._lock:
            self._tabs.pop(client_id, None)

    # ------------------------------------------------------------------ actions
    def _toggle(self, cid: int) -> None:
        with self._lock:
            view = self._view
            w = self._tabs.get(cid)
            if view is not None and view.status == "recording":
                self._act(cid, "stop", lambda: self.port.stop(view.id))
                self._started_s = None
            elif w is not None:
                name = str(w.name.value).strip() or "episode"
                if view is not None and view.status == "stopped":
                    # An undecided take is kept: a new take never reuses or hides it.
                    self._act(cid, "keep", lambda: self.port.keep(view.id))
                if self._act(cid, "record", lambda: self.port.start(name, str(w.task.value))):
                    self._started_s = time.monotonic()
        self.refresh()

    def _decide(self, cid: int, *, keep: bool) -> None:
        with self._lock:
            view = self._view
            if view is None or view.status not in ("stopped", "recording"):
                return
            what = "keep" if keep else "discard"
            if keep and view.status == "recording":
                return
            fn = self.port.keep if keep else self.port.discard
            if self._act(cid, what, lambda: fn(view.id)):
                self._view = None
                self._started_s = None
        self.refresh()

    def _act(self, cid: int, what: str, fn: Any) -> bool:
        try:
            self._view = fn()
        except ReplicaError as exc:
            self._tell(cid, f"{what} failed", str(exc))
            return False
        except Exception as exc:
            log.exception("ui: recording %s failed", what)
            self._tell(cid, f"{what} failed", f"{type(exc).__name__}: {exc}")
            return False
        return True

    def _tell(self, cid: int, title: str, body: str) -> None:
        if self._notify is not None:
            self._notify(cid, title, body)

    # ------------------------------------------------------------------ showing
    def refresh(self) -> None:
        """Follow the recorder (an episode may start or stop over REST too) and redraw."""
        with self._lock:
            try:
                active = self.port.active()
                if active is not None:
                    if self._view is None or self._view.id != active.id:
                        self._started_s = time.monotonic() - active.duration_s
                    self._view = active
                elif self._view is not None and self._view.status == "recording":
                    self._view = self.port.get(self._view.id)  # stopped elsewhere
                    self._started_s = None
            except ReplicaError:
                self._view = None
            except Exception:
                log.exception("ui: reading the recorder failed")
            tabs = list(self._tabs.values())
        for w in tabs:
            try:
                self._show(w)
            except Exception:  # a tab that closed meanwhile
                log.debug("ui: record panel update dropped")

    def _show(self, w: _Widgets) -> None:
        view = self._view
        recording = view is not None and view.status == "recording"
        undecided = view is not None and view.status == "stopped"
        elapsed = None
        if recording and self._started_s is not None:
            elapsed = time.monotonic() - self._started_s
        label = "Stop" if recording else "Record"
        if w.record.label != label:
            w.record.label = label
        w.keep.disabled = not undecided
        w.discard.disabled = not (undecided or recording)
        w.name.disabled = recording
        w.task.disabled = recording
        text = timer_text(view, elapsed)
        if w.status.content != text:
            w.status.content = text

    @property
    def view(self) -> EpisodeView | None:
        return self._view


__all__ = ["EpisodeView", "RecordPanel", "RecordPort", "timer_text"]
