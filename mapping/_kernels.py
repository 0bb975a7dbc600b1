"""Compiled (numba) evaluation of step maps; placeholder until the kernels land."""

from __future__ import annotations

import numpy as np

NO_PREFIX = np.zeros(0)


def enabled() -> bool:
    return False
