"""Errors of the simulation / control package."""

from __future__ import annotations

from mapping.errors import ReplicaError


class SimError(ReplicaError):
    """Base of the errors raised by `sim`."""


class BackendError(SimError):
    """A robot backend cannot do what was asked (unknown robot, wrong command length, closed)."""


class TargetError(SimError):
    """A target pose was refused (non-finite, outside the workspace box, unreachable)."""


class AdmissionError(SimError):
    """A map cannot be made active (it folds, or is steeper than allowed) unless forced."""
