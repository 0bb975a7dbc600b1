"""`server.child_process.ChildProcess` with real processes: its ready line, a clear error when
the line never comes or the child exits first, and a child that dies with its parent."""

from __future__ import annotations

import signal
import sys
import time

import psutil
import pytest

from server.child_process import ChildNotReadyError, ChildProcess
from server.errors import ServerError


def python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_ready_marker_is_found_and_output_kept():
    code = (
        "import sys, time\n"
        "print('warming up', flush=True)\n"
        "print('x: ready port=41', flush=True)\n"
        "print('oops', file=sys.stderr, flush=True)\n"
        "time.sleep(60)\n"
    )
    child = ChildProcess(python(code), "x: ready", name="x")
    try:
        assert child.wait_ready(30) is child and child.ready
        assert child.lines[:2] == ["warming up\n", "x: ready port=41\n"]
        assert child.search(r"port=(\d+)").group(1) == "41"
        deadline = time.monotonic() + 10
        while "oops\n" not in child.lines and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "oops\n" in child.lines  # stderr is drained too
    finally:
        code = child.stop()
    assert code == -signal.SIGTERM


def test_a_marker_that_never_comes_is_a_clear_error_and_the_child_is_stopped():
    child = ChildProcess(
        python("import time\nprint('hello', flush=True)\ntime.sleep(60)"),
        "x: ready",
        name="sleeper",
    )
    t0 = time.monotonic()
    with pytest.raises(
        ChildNotReadyError, match=r"sleeper: did not print 'x: ready' within 0.5 s"
    ) as err:
        child.wait_ready(0.5)
    assert time.monotonic() - t0 < 10
    assert "hello" in str(err.value) and isinstance(err.value, ServerError)
    assert child.proc.poll() is not None


def test_a_child_that_exits_first_fails_at_once_with_its_code():
    child = ChildProcess(python("print('bad flag', flush=True)\nraise SystemExit(3)"), "x: ready")
    t0 = time.monotonic()
    with pytest.raises(ChildNotReadyError, match=r"exited with code 3 before printing 'x: ready'"):
        child.wait_ready(60)
    assert time.monotonic() - t0 < 10  # not the whole timeout


def test_the_child_dies_with_its_parent():
    """A parent (a real process) starts a ChildProcess and is SIGKILLed: the child goes too."""
    code = (
        "import sys, time\n"
        "from server.child_process import ChildProcess\n"
        "c = ChildProcess([sys.executable, '-c', 'import time; print(\"g: ready\", flush=True); "
        "time.sleep(120)'], 'g: ready').wait_ready(30)\n"
        "print(f'parent: ready child={c.proc.pid}', flush=True)\n"
        "time.sleep(120)\n"
    )
    parent = ChildProcess(python(code), "parent: ready", name="parent")
    try:
        parent.wait_ready(60)
        pid = int(parent.search(r"child=(\d+)").group(1))
        assert not gone(pid) and psutil.Process(pid).ppid() == parent.proc.pid
        parent.kill()
        deadline = time.monotonic() + 10
        while not gone(pid) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert gone(pid), "the child outlived its SIGKILLed parent"
    finally:
        parent.stop()
        if "pid" in locals() and not gone(pid):
            psutil.Process(pid).kill()  # the failing case must not leave it behind
