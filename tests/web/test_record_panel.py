"""The record button in chromium: record with a timer, stop, discard, record again, keep."""

from __future__ import annotations

import re

import pytest

from server.recording import read_mcap
from tests.web.conftest import screenshot, wait_for

pytestmark = pytest.mark.browser


def _recordings(stack):
    return stack.services.recordings


def test_record_button_timer_keep_and_discard(clear, tabs):
    stack = clear
    page, other = tabs
    rec = _recordings(stack)
    record = page.get_by_role("button", name="Record", exact=True)
    panel = wait_for(lambda: stack.ui.record_panel, 5, "the record panel")

    def set_name(text: str) -> None:
        # Typed into this tab's field (set on its handle: the value the button reads).
        panel._tabs[page.client_id].name.value = text

    set_name("ui-take-1")
    record.click()
    active = wait_for(lambda: rec.active(), 10, "the episode to start")
    assert active.name == "ui-take-1"
    # The timer runs, in this tab and in the other one (one recorder for the server).
    page.get_by_text(re.compile(r"REC 00:0[1-9]")).wait_for(state="visible", timeout=20_000)
    other.get_by_text(re.compile(r"REC 00:")).first.wait_for(state="visible", timeout=20_000)
    screenshot(page, "20_recording")
    page.get_by_role("button", name="Stop", exact=True).click()
    wait_for(lambda: rec.active() is None, 10, "the episode to stop")
    page.get_by_text(re.compile("keep or discard")).wait_for(state="visible", timeout=10_000)
    first = rec.get(active.id)
    # The every-tick key is lossless (BLOCK), even with the browser, the UI and serve in one
    # loaded process (with DROP, CI lost 4 of ~950 ticks here: Zenoh's queue overflowed).
    assert first.status.value == "stopped" and first.frames > 100
    sent_late = {c: s.get("states_dropped") for c, s in stack.loop.states().items()}
    assert first.dropped == 0, (first.dropped, first.frames, "outbox dropped", sent_late)
    assert first.file.exists()

    page.get_by_role("button", name="Discard", exact=True).click()
    wait_for(lambda: rec.get(active.id).status.value == "discarded", 10, "the discard")
    assert not first.file.exists()

    # The next take is a new file: nothing of the discarded one reaches it.
    set_name("ui-take-2")
    page.get_by_text("not recording").wait_for(state="visible", timeout=10_000)
    record.click()
    second = wait_for(lambda: rec.active(), 10, "the second episode")
    assert second.id != active.id and second.name == "ui-take-2"
    page.get_by_text(re.compile(r"REC 00:0[1-9]")).wait_for(state="visible", timeout=20_000)
    page.get_by_role("button", name="Stop", exact=True).click()
    keep = page.get_by_role("button", name="Keep", exact=True)
    wait_for(lambda: keep.is_enabled(), 10, "Keep to be enabled")
    keep.click()
    wait_for(lambda: rec.get(second.id).status.value == "kept", 10, "the keep")
    kept = rec.get(second.id)
    raw = read_mcap(kept.file)
    assert raw.complete and raw.count("/loop") == kept.frames
    assert raw.metadata["episode"]["name"] == "ui-take-2"
    first_tick = raw.messages["/loop"][0][0] * 1e-9
    assert first_tick >= first.stopped_at  # after the discarded take ended
    screenshot(page, "21_kept")
