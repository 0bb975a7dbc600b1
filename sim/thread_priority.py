"""Raising the calling OS thread's scheduling priority (Linux; a no-op where not allowed)."""

from __future__ import annotations

import os
import threading

__all__ = ["raise_thread_priority"]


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
