"""Small value checks shared by the configuration classes."""

from __future__ import annotations


def is_count(value, minimum: int = 1) -> bool:
    """Whether ``value`` is an integer (not a bool) of at least ``minimum``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum
