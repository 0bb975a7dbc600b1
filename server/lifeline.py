"""Child processes die with their parent, however the parent ends (even `kill -9`).

Two mechanisms, because each misses a case: `prctl(PR_SET_PDEATHSIG)` signals the child when
the *thread* that forked it ends (and only for its direct parent), and a watcher thread waits
on a pidfd of any chosen process (e.g. `replica serve` for a fit worker whose direct parent is
multiprocessing's forkserver).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def on_parent_death() -> Callable[[], None] | None:
    """A `preexec_fn` for `subprocess.Popen` (None off Linux): the child gets SIGTERM when the
    thread that started it ends (PR_SET_PDEATHSIG survives exec); for children of long-lived
    threads. `prctl` is looked up here, in the parent: between fork and exec the child only
    calls it (no dlopen, whose locks another thread may have held at the fork)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    sig = int(signal.SIGTERM)

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)

    return preexec


def die_with(pid: int, sig: int = signal.SIGTERM, grace_s: float = 3.0) -> None:
    """End this process with `sig` when process `pid` ends; `os._exit` if it is still here
    `grace_s` later (a signal handler that hangs must not keep an orphan alive)."""
    if sys.platform.startswith("linux") and pid == os.getppid():
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    try:
        fd = os.pidfd_open(pid)
    except (OSError, AttributeError):
        fd = None
    if fd is None and not _alive(pid):
        _end(sig, grace_s)
        return

    def watch() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:  # no pidfd (old kernel): poll
            while _alive(pid):
                time.sleep(0.1)
        _end(sig, grace_s)

    threading.Thread(target=watch, name=f"replica-lifeline-{pid}", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _end(sig: int, grace_s: float) -> None:
    with contextlib.suppress(OSError):
        os.kill(os.getpid(), sig)
    time.sleep(grace_s)
    os._exit(1)
