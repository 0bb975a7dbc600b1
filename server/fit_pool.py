"""Map fits in worker processes, so a long fit (TA-DIFF: seconds of Python and numpy) never
holds the API process's GIL: evaluations and the control loop stay responsive.

One pool per process, created on the first fit (`forkserver`, with `mapping` preloaded so
a worker starts in milliseconds), shared by every app in the process.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing
import os
import signal
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from server.errors import FitError

_lock = threading.Lock()
#: The fit workers' nice value (the forkserver inherits serve's raised one).
FIT_NICE = 0
_pool: ProcessPoolExecutor | None = None
_workers = 0


def _get(workers: int) -> ProcessPoolExecutor:
    global _pool, _workers
    with _lock:
        if _pool is None or _workers != workers:
            if _pool is not None:
                _pool.shutdown(wait=False, cancel_futures=True)
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(["numpy", "scipy", "mapping"])
            _pool = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=ctx,
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
            _workers = workers
        return _pool


def _worker_init(server_pid: int) -> None:
    """In each worker: die with the server (the worker's parent is the forkserver, which
    outlives a `kill -9` of the server), drop the priority serve's event loop has (a fit is
    seconds of batch work, never ahead of the host's other processes), then warm up."""
    from server.lifeline import die_with

    die_with(server_pid, signal.SIGKILL, grace_s=0.0)
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, FIT_NICE)
    warm()


def warm() -> None:
    """Load (or compile) mapping's numba kernels once, so no fit or evaluation waits for the
    compiler."""
    from mapping import warmup

    warmup()


def shutdown(wait: bool = True) -> None:
    """Stop the workers (a running fit finishes first when `wait`); the next fit restarts."""
    global _pool
    with _lock:
        if _pool is not None:
            _pool.shutdown(wait=wait, cancel_futures=True)
            _pool = None


atexit.register(shutdown)


def fit_job(
    method: str,
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None,
    dst_wxyz: np.ndarray | None,
    options: dict[str, Any],
    lo: np.ndarray,
    hi: np.ndarray,
    spacing_m: float,
) -> tuple[dict[str, Any], Any]:
    """(map.to_dict(), quality) — runs in a worker process."""
    import mapping

    fitted = mapping.fit(method, src, dst, src_wxyz=src_wxyz, dst_wxyz=dst_wxyz, **options)
    quality = mapping.quality(fitted, lo, hi, spacing=spacing_m)
    return fitted.to_dict(), quality


def fit_in_worker(workers: int, *args: Any) -> tuple[Any, Any]:
    """Run `fit_job(*args)` in the pool; returns (mapping.Map, quality). Exceptions of the fit
    (MappingError, ...) come back as themselves."""
    import mapping

    try:
        params, quality = _get(workers).submit(fit_job, *args).result()
    except BrokenProcessPool:
        shutdown(wait=False)
        raise FitError("fit failed: the fit worker process died; try again") from None
    return mapping.from_dict(params), quality
