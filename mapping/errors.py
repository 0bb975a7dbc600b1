"""Error types. `ReplicaError` is the base of every error the product raises on purpose.

It lives here because `mapping` is the bottom layer: every other package may import it,
and `mapping` imports none of them.
"""

from __future__ import annotations


class ReplicaError(Exception):
    """Base of all of replica's own errors."""


class MappingError(ReplicaError, ValueError):
    """Bad input to the mapping package (the message names the argument and the problem)."""
