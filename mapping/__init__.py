"""Diffeomorphic maps between robot workspaces (pure numpy/scipy)."""

from mapping.errors import MappingError, ReplicaError

__all__ = ["MappingError", "ReplicaError"]
