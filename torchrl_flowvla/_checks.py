"""The validators every module shares (a leaf: it imports nothing of the package).

``is_int`` is "an integer but not a bool": ``True`` is an ``int`` in Python, and a config
value of ``true`` where a count belongs is a mistake to name, not the number 1.
"""

from __future__ import annotations

import numbers

__all__ = ["is_int", "is_real"]


def is_int(value) -> bool:
    """An integer (any ``numbers.Integral``, numpy's included), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value) -> bool:
    """A real number (any ``numbers.Real``), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)
