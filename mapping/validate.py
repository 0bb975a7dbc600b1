"""Input validation shared by `fit`, every method and every `Map` (raises `MappingError`)."""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from mapping.errors import MappingError

#: two keypoints closer than this [m] count as duplicates
DUPLICATE_TOL_M = 1e-6
#: a quaternion whose norm is below this is "zero"
ZERO_QUAT_TOL = 1e-9


def _as_float(name: str, value: Any) -> np.ndarray:
    if value is None:
        raise MappingError(f"{name}: expected an array, got None")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise MappingError(
            f"{name}: expected an array of numbers, got {type(value).__name__}"
        ) from None
    return arr


def _finite(name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise MappingError(f"{name}: NaN or inf at row {row}")


def as_points(name: str, value: Any, *, allow_single: bool = True) -> tuple[np.ndarray, bool]:
    """`(N, 3)` float array and whether the input was a single `(3,)` point."""
    arr = _as_float(name, value)
    if arr.ndim == 1 and allow_single:
        if arr.shape != (3,):
            raise MappingError(f"{name}: expected shape (3,) or (N, 3), got {arr.shape}")
        arr = arr[None, :]
        single = True
    elif arr.ndim == 2 and arr.shape[1] == 3:
        single = False
    else:
        want = "(3,) or (N, 3)" if allow_single else "(K, 3)"
        raise MappingError(f"{name}: expected shape {want}, got {arr.shape}")
    _finite(name, arr)
    return arr, single


def as_quats(name: str, value: Any, n: int | None = None) -> tuple[np.ndarray, bool]:
    """`(N, 4)` unit quaternions (wxyz) and whether the input was a single `(4,)`."""
    arr = _as_float(name, value)
    if arr.ndim == 1:
        if arr.shape != (4,):
            raise MappingError(f"{name}: expected shape (4,) or (N, 4) (wxyz), got {arr.shape}")
        arr = arr[None, :]
        single = True
    elif arr.ndim == 2 and arr.shape[1] == 4:
        single = False
    else:
        raise MappingError(f"{name}: expected shape (4,) or (N, 4) (wxyz), got {arr.shape}")
    _finite(name, arr)
    norms = np.linalg.norm(arr, axis=1)
    bad = np.flatnonzero(norms < ZERO_QUAT_TOL)
    if bad.size:
        raise MappingError(
            f"{name}: zero quaternion at row {int(bad[0])} (wxyz must be a rotation)"
        )
    if n is not None and arr.shape[0] != n and not single:
        raise MappingError(f"{name}: expected {n} rows to match the positions, got {arr.shape[0]}")
    return arr / norms[:, None], single


def keypoints(name: str, value: Any) -> np.ndarray:
    """`(K, 3)` keypoints, K >= 1, finite, without duplicates."""
    arr, _ = as_points(name, value, allow_single=False)
    if arr.shape[0] < 1:
        raise MappingError(f"{name}: needs at least one keypoint, got 0 rows")
    check_distinct(name, arr)
    return arr


def check_distinct(name: str, arr: np.ndarray) -> None:
    if arr.shape[0] < 2:
        return
    d = np.linalg.norm(arr[:, None, :] - arr[None, :, :], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    i, j = np.unravel_index(np.argmin(d), d.shape)
    if d[i, j] < DUPLICATE_TOL_M:
        i, j = sorted((int(i), int(j)))
        raise MappingError(
            f"{name}: keypoints {i} and {j} coincide (closer than {DUPLICATE_TOL_M:g} m); "
            "a map cannot send one point to two places or two points to one"
        )


def common_inputs(
    src: Any, dst: Any, src_wxyz: Any, dst_wxyz: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Validate the inputs every method shares; returns clean float arrays."""
    s = keypoints("src", src)
    d = keypoints("dst", dst)
    if s.shape[0] != d.shape[0]:
        raise MappingError(
            f"dst: {d.shape[0]} keypoints do not match src's {s.shape[0]} (row k of one "
            "corresponds to row k of the other)"
        )
    if (src_wxyz is None) != (dst_wxyz is None):
        missing = "dst_wxyz" if dst_wxyz is None else "src_wxyz"
        raise MappingError(f"{missing}: give both src_wxyz and dst_wxyz, or neither")
    sq = dq = None
    if src_wxyz is not None:
        sq, _ = as_quats("src_wxyz", src_wxyz)
        dq, _ = as_quats("dst_wxyz", dst_wxyz)
        for nm, q in (("src_wxyz", sq), ("dst_wxyz", dq)):
            if q.shape[0] != s.shape[0]:
                raise MappingError(
                    f"{nm}: {q.shape[0]} orientations do not match the {s.shape[0]} keypoints"
                )
    return s, d, sq, dq


def check_options(method: str, func: Callable[..., Any], options: Mapping[str, Any]) -> None:
    """Reject option names that are not keyword-only parameters of the method function."""
    params = inspect.signature(func).parameters
    allowed = {n for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}
    takes_var = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    if takes_var:
        return
    unknown = sorted(set(options) - allowed)
    if unknown:
        known = ", ".join(sorted(allowed)) or "none"
        raise MappingError(
            f"options: unknown option(s) {', '.join(unknown)} for method {method!r} "
            f"(known: {known})"
        )


def positive(
    name: str, value: Any, *, upper: float | None = None, inclusive: bool = False
) -> float:
    """A finite float > 0 (and < upper, or <= upper with inclusive)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MappingError(f"{name}: expected a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v <= 0:
        raise MappingError(f"{name}: expected a finite number > 0, got {value!r}")
    if upper is not None and (v > upper or (v == upper and not inclusive)):
        op = "<=" if inclusive else "<"
        raise MappingError(f"{name}: expected a value {op} {upper:g}, got {value!r}")
    return v


def non_negative(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MappingError(f"{name}: expected a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v < 0:
        raise MappingError(f"{name}: expected a finite number >= 0, got {value!r}")
    return v


def count(name: str, value: Any, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise MappingError(f"{name}: expected an integer, got {value!r}")
    if value < minimum:
        raise MappingError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


def flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise MappingError(f"{name}: expected true or false, got {value!r}")
    return bool(value)


def choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise MappingError(
            f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}"
        )
    return str(value)


def min_keypoints(method: str, k: int, minimum: int) -> None:
    if k < minimum:
        raise MappingError(f"src: method {method!r} needs at least {minimum} keypoints, got {k}")
