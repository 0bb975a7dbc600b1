"""The certified map "cdiff" (issue 9): the public names of `mapping.cdiff`.

`mapping.cdiff` holds it by part: `certificate`, `swirls`, `reference` (numpy evaluation),
`map` (`CertifiedMap`), `search` (candidates, steps, ranking), `fit` (`fit_cdiff`), `warmup`.
See `mapping/cdiff/__init__.py` for the maths and `mapping/README.md`, "cdiff".
"""

from __future__ import annotations

from mapping.cdiff.certificate import Certificate, make_certificate
from mapping.cdiff.fit import MIN_KEYPOINTS, fit_cdiff
from mapping.cdiff.map import CertifiedMap
from mapping.cdiff.reference import orientation_numpy, position_numpy, ramp_numpy, swirl_numpy
from mapping.cdiff.swirls import (
    SWIRL_COLUMNS,
    as_swirls,
    hyperbolic_shear,
    shear_norm,
    swirl_gradient_bound,
)
from mapping.cdiff.warmup import warmup

__all__ = [
    "MIN_KEYPOINTS",
    "SWIRL_COLUMNS",
    "Certificate",
    "CertifiedMap",
    "as_swirls",
    "fit_cdiff",
    "hyperbolic_shear",
    "make_certificate",
    "orientation_numpy",
    "position_numpy",
    "ramp_numpy",
    "shear_norm",
    "swirl_gradient_bound",
    "swirl_numpy",
    "warmup",
]
