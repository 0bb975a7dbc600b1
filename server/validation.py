"""Checks shared by the services (the REST schemas check shapes; these check meaning).

The UI calls the services directly, so every value is checked here too: a clear error naming
the field, never a silent clamp.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np

from server.errors import InvalidInputError

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_NAME_RE = re.compile(NAME_PATTERN)
MAX_ABS_POSITION_M = 100.0
# A client computing quaternions in float32 or rounding to 4 decimals stays within this;
# anything further from unit norm is a mistake, not noise.
QUAT_NORM_TOLERANCE = 1e-2
SOURCES = ("manual", "apriltag")


def check_name(value: object, field: str) -> str:
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise InvalidInputError(
            f"{field}: must be 1-64 characters of letters, digits, '_', '.', '-' "
            f"starting with a letter or digit (got {value!r})",
            field=field,
        )
    return value


def check_position(value: object, field: str) -> tuple[float, float, float]:
    """A finite 3-vector [m] within +-MAX_ABS_POSITION_M."""
    arr = _floats(value, 3, field)
    if np.any(np.abs(arr) > MAX_ABS_POSITION_M):
        raise InvalidInputError(
            f"{field}: coordinates must be within +-{MAX_ABS_POSITION_M:g} m", field=field
        )
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def check_vector3(value: object, field: str) -> tuple[float, float, float]:
    arr = _floats(value, 3, field)
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def check_wxyz(value: object, field: str) -> tuple[float, float, float, float]:
    """A unit quaternion (w, x, y, z); renormalised only within QUAT_NORM_TOLERANCE."""
    arr = _floats(value, 4, field)
    norm = float(np.linalg.norm(arr))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise InvalidInputError(
            f"{field}: must be a unit quaternion [w, x, y, z] (norm is {norm:.4g})", field=field
        )
    arr = arr / norm
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


def check_positions(value: object, field: str) -> np.ndarray:
    """(N, 3) finite positions."""
    arr = _array(value, field)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInputError(f"{field}: must have shape (N, 3), got {arr.shape}", field=field)
    return arr


def check_source(value: object, field: str) -> str:
    if value not in SOURCES:
        raise InvalidInputError(f"{field}: must be one of {list(SOURCES)}", field=field)
    return str(value)


def _array(value: object, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{field}: must be numbers", field=field) from None
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{field}: must be finite (no NaN or inf)", field=field)
    return arr


def _floats(value: object, n: int, field: str) -> np.ndarray:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise InvalidInputError(f"{field}: must be a list of {n} numbers", field=field)
    if len(value) != n:
        raise InvalidInputError(
            f"{field}: must have exactly {n} numbers, got {len(value)}", field=field
        )
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
            raise InvalidInputError(f"{field}: must be a list of {n} numbers", field=field)
        if not math.isfinite(float(v)):
            raise InvalidInputError(f"{field}: must be finite (no NaN or inf)", field=field)
    return np.asarray(value, dtype=float)
