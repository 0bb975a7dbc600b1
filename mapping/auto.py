"""`method="auto"`: which method `fit` runs for the keypoints given.

The certified map (`"cdiff"`) handles every K >= 1, with or without orientations, always
interpolates the keypoints and is proven never to fold, so it is the choice for every input;
the function exists so that the policy can grow (e.g. a cheaper method for K = 1) without
touching `fit` or its callers.
"""

from __future__ import annotations

import numpy as np


def choose_method(
    src: np.ndarray,
    dst: np.ndarray,
    src_wxyz: np.ndarray | None = None,
    dst_wxyz: np.ndarray | None = None,
) -> str:
    """The method name for these (already validated) keypoints: always `"cdiff"`."""
    del src, dst, src_wxyz, dst_wxyz
    return "cdiff"
