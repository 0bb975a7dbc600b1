"""`method="auto"` picks the certified map for every input."""

from __future__ import annotations

import numpy as np

import mapping
from mapping import quat
from mapping.auto import choose_method


def test_auto_chooses_cdiff_for_any_k_and_orientations() -> None:
    rng = np.random.default_rng(0)
    for K in (1, 2, 4, 9):
        src, dst = rng.uniform(0.1, 0.6, (K, 3)), rng.uniform(0.1, 0.6, (K, 3))
        assert choose_method(src, dst, None, None) == "cdiff"
        sq = quat.normalize(rng.normal(size=(K, 4)))
        dq = quat.normalize(rng.normal(size=(K, 4)))
        m = mapping.fit("auto", src, dst, src_wxyz=sq, dst_wxyz=dq)
        assert m.method == "cdiff" and m.report.method == "cdiff"
        assert m.report.error_max_m <= 1e-4
        assert m.report.orientation_error_max_rad < 1e-7


def test_auto_passes_options_to_the_chosen_method() -> None:
    rng = np.random.default_rng(1)
    src, dst = rng.uniform(0.1, 0.6, (5, 3)), rng.uniform(0.1, 0.6, (5, 3))
    m = mapping.fit("auto", src, dst, mu=0.5, width=1.0)
    assert max(m.certificate.step_lipschitz) <= 0.5
