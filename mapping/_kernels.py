"""The one way to the compiled (numba) kernels: switched here, imported lazily from here.

Three kernel modules hold numba-compilable code, each function decorated with this module's
`njit` (numba's `njit(cache=True)`, or the identity when numba is off): `_kernels_steps` (step
maps: DIFF, R-DIFF, TA-DIFF evaluation, TA-DIFF's minimiser), `_kernels_cdiff` (the certified
map) and `_kernels_gao` (DIFF as Gao et al.'s code). Nothing imports them but the accessors
below (`steps()`, `cdiff()`, `gao()`), so `import mapping` loads neither numba nor the
kernels, and they are compiled (or loaded from numba's on-disk cache) on first use;
`mapping.warmup()` does that ahead of time. `REPLICA_MAPPING_NUMBA=0`, or `set_enabled(False)`,
selects the numpy reference paths instead (also used if numba is missing); `python(module)`
gives a kernel module's functions as plain Python (the certified map's numba-free path).
This module imports nothing from `mapping`: the kernels sit below everything else.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np

NO_PREFIX = np.zeros(0)

_enabled: bool | None = None
_numba: bool | None = None


def _numba_wanted() -> bool:
    """numba importable and not switched off by `REPLICA_MAPPING_NUMBA=0`."""
    global _numba
    if _numba is None:
        if os.environ.get("REPLICA_MAPPING_NUMBA", "1").strip().lower() in ("0", "false", "no"):
            _numba = False
        else:
            try:
                import numba  # noqa: F401
            except ImportError:  # pragma: no cover - numba is a dependency
                _numba = False
            else:
                _numba = True
    return _numba


def enabled() -> bool:
    """Whether maps and fits use the compiled kernels (else the numpy reference paths)."""
    return _numba_wanted() if _enabled is None else _enabled


def set_enabled(flag: bool) -> None:
    """Switch between the compiled kernels (True) and the numpy reference (False)."""
    global _enabled
    _enabled = bool(flag)


def njit(*args: Any, **options: Any) -> Any:
    """`numba.njit(cache=True, **options)` when numba is there (and not switched off by the
    environment), else the function itself (plain Python). Used bare (`@njit`) or with
    options. `set_enabled` does not change it: it picks which path callers take."""
    if _numba_wanted():
        import numba

        jit = numba.njit(cache=True, **options)
    else:

        def jit(f: Callable[..., Any]) -> Callable[..., Any]:
            return f

    if len(args) == 1 and callable(args[0]) and not options:
        return jit(args[0])
    return jit


def _module(name: str) -> ModuleType:
    return importlib.import_module(f"mapping._kernels_{name}")


def steps() -> ModuleType:
    """Step-map kernels (`mapping._kernels_steps`)."""
    return _module("steps")


def cdiff() -> ModuleType:
    """Certified-map kernels (`mapping._kernels_cdiff`)."""
    return _module("cdiff")


def gao() -> ModuleType:
    """The compiled pieces of `variant="gao"` (`mapping._kernels_gao`)."""
    return _module("gao")


def python(module: ModuleType) -> SimpleNamespace:
    """A kernel module's public functions as plain Python (`py_func` of the compiled ones;
    their helpers stay compiled when numba is on)."""
    return SimpleNamespace(
        **{
            name: getattr(f, "py_func", f)
            for name, f in vars(module).items()
            if not name.startswith("_")
            and callable(f)
            and getattr(f, "__module__", None) in (module.__name__, None)
        }
    )
