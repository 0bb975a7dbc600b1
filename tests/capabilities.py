"""What this process may do to its own scheduling (tests check the capability, not the user
id: root in a default container may not raise a priority)."""

from __future__ import annotations


def os_allows_nice(nice: int) -> bool:
    """Whether this process may give one of its threads `nice` (a throwaway thread tries):
    root in a default container, without CAP_SYS_NICE, may not; a user with RLIMIT_NICE may."""
    import os
    import threading

    allowed: list[bool] = []

    def probe() -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
            allowed.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == nice)
        except OSError:
            allowed.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return allowed[0]
