"""Diffeomorphic maps between robot workspaces (pure numpy/scipy, numba kernels for speed).

    m = mapping.fit("tadiff", src, dst)          # (K, 3) keypoints [m]
    m.position(p); m.orientation(p, wxyz); m.jacobian(p); m.inverse_position(p_hat)
    mapping.quality(m, lo, hi, spacing=0.02)     # max gradient, folds
    mapping.from_dict(m.to_dict())

See mapping/README.md.
"""

from mapping._warmup import warmup
from mapping.api import METHODS, fit
from mapping.auto import choose_method
from mapping.base import FitReport, Map
from mapping.certified import Certificate, CertifiedMap, fit_cdiff
from mapping.errors import MappingError, ReplicaError
from mapping.quality import Quality, quality
from mapping.serialization import from_dict, register_kind

__all__ = [
    "METHODS",
    "Certificate",
    "CertifiedMap",
    "FitReport",
    "Map",
    "MappingError",
    "Quality",
    "ReplicaError",
    "choose_method",
    "fit",
    "fit_cdiff",
    "from_dict",
    "quality",
    "register_kind",
    "warmup",
]
