"""`from_dict`: restore any map from `Map.to_dict()` output, dispatching on its `kind`."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from mapping.base import FORMAT, VERSION, Map
from mapping.errors import MappingError

#: kind -> "module:Class"; the class has `from_dict(d) -> Map`. Imported lazily.
KINDS: dict[str, str] = {
    "steps": "mapping.steps:StepMap",
    "kabsch": "mapping.baselines:RigidMap",
    "affine": "mapping.baselines:AffineMap",
    "tps": "mapping.baselines:ThinPlateMap",
    "cdiff": "mapping.certified:CertifiedMap",
}


def register_kind(kind: str, target: str) -> None:
    """Register a map class (`"module:Class"`) for `from_dict` under `kind`."""
    KINDS[kind] = target


def from_dict(d: Mapping[str, Any]) -> Map:
    """Restore a map from `Map.to_dict()` output (raises `MappingError` when malformed)."""
    if not isinstance(d, Mapping):
        raise MappingError(f"d: expected a mapping from Map.to_dict(), got {type(d).__name__}")
    if d.get("format") != FORMAT:
        raise MappingError(f"d: format {d.get('format')!r} is not {FORMAT!r}")
    version = d.get("version")
    if not isinstance(version, int) or version > VERSION or version < 1:
        raise MappingError(f"d: unsupported version {version!r} (this build reads 1..{VERSION})")
    kind = d.get("kind")
    if kind not in KINDS:
        raise MappingError(f"d: unknown map kind {kind!r} (known: {', '.join(KINDS)})")
    module_name, cls_name = KINDS[kind].split(":")
    try:
        cls = getattr(importlib.import_module(module_name), cls_name)
    except (ModuleNotFoundError, AttributeError):
        raise MappingError(f"d: map kind {kind!r} is not available in this build") from None
    return cls.from_dict(d)
