"""Raising the calling OS thread's scheduling priority (Linux; a no-op where not allowed)."""

from __future__ import annotations

import os
import threading

__all__ = ["HEARTBEAT_FIFO_PRIORITY", "raise_heartbeat_priority", "raise_thread_priority"]


def raise_thread_priority(fifo: int | None, nice: int | None) -> tuple[bool | None, bool | None]:
    """Ask SCHED_FIFO priority `fifo` (1..99) and nice value `nice` for the calling thread
    alone (a thread is its own task on Linux). Either needs root or CAP_SYS_NICE; without, the
    thread keeps what it had. Returns (got SCHED_FIFO, got the nice value), None where not
    asked. The kernel's RT throttling still leaves 5 % of each core to everything else."""
    tid = threading.get_native_id()
    got_fifo = got_nice = None
    if fifo is not None:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo))
            got_fifo = True
        except (PermissionError, OSError, AttributeError):
            got_fifo = False
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
            got_nice = True
        except (PermissionError, OSError, AttributeError):
            got_nice = False
    return got_fifo, got_nice


HEARTBEAT_FIFO_PRIORITY = 10
"""SCHED_FIFO priority of heartbeat threads: the controllers' loop threads' class."""


def raise_heartbeat_priority() -> bool:
    """For a thread that keeps a 0.2 s watchdog fed (~20 us of Python every few tens of ms):
    on a saturated machine a normal thread can wait that long for a core. SCHED_FIFO where
    the process may, else nice -10. Returns whether it got SCHED_FIFO."""
    fifo, _ = raise_thread_priority(HEARTBEAT_FIFO_PRIORITY, None)
    if not fifo:
        raise_thread_priority(None, -10)
    return bool(fifo)
