"""`fit`: one entry point for every method; validation of the common inputs happens here."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from mapping import validate
from mapping.base import Map
from mapping.errors import MappingError

#: method -> "module:function" (imported lazily). Every function has the signature
#: `(src, dst, src_wxyz, dst_wxyz, *, **options) -> Map` and receives validated arrays.
_FITTERS: dict[str, str] = {
    "diff": "mapping.diff:fit_diff",
    "rdiff": "mapping.rdiff:fit_rdiff",
    "tadiff": "mapping.tadiff:fit_tadiff",
    "cdiff": "mapping.certified:fit_cdiff",
    "kabsch": "mapping.baselines:fit_kabsch",
    "affine": "mapping.baselines:fit_affine",
    "tps": "mapping.baselines:fit_tps",
}

#: every method name `fit` accepts ("auto" picks one of the others)
METHODS: tuple[str, ...] = ("diff", "rdiff", "tadiff", "cdiff", "auto", "kabsch", "affine", "tps")


def _load(method: str) -> tuple[Callable[..., Map], Any]:
    module_name, func_name = _FITTERS[method].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise MappingError(f"method: {method!r} is not available in this build") from None
        raise
    return getattr(module, func_name), module


def fit(
    method: str,
    src: Any,
    dst: Any,
    *,
    src_wxyz: Any = None,
    dst_wxyz: Any = None,
    **options: Any,
) -> Map:
    """Fit a map sending keypoints `src` (K, 3) [m] to `dst` (K, 3), and orientations
    `src_wxyz` to `dst_wxyz` (K, 4) when given. See `mapping/README.md` for each method's
    options and defaults."""
    if not isinstance(method, str) or method not in METHODS:
        raise MappingError(f"method: unknown method {method!r} (known: {', '.join(METHODS)})")
    s, d, sq, dq = validate.common_inputs(src, dst, src_wxyz, dst_wxyz)
    if method == "auto":
        from mapping.auto import choose_method

        chosen = choose_method(s, d, sq, dq)
        if chosen == "auto" or chosen not in METHODS:
            raise MappingError(f"method: 'auto' chose an unknown method {chosen!r}")
        method = chosen
    func, module = _load(method)
    validate.check_options(method, func, options)
    validate.min_keypoints(method, s.shape[0], int(getattr(module, "MIN_KEYPOINTS", 1)))
    # every method gets its own copies
    return func(
        s.copy(),
        d.copy(),
        None if sq is None else sq.copy(),
        None if dq is None else dq.copy(),
        **options,
    )


def fitter(method: str) -> Callable[..., Map]:
    """The method function behind `fit(method, ...)` (for introspection of its options)."""
    if method not in _FITTERS:
        raise MappingError(f"method: unknown method {method!r}")
    return _load(method)[0]
