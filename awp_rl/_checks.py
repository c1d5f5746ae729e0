"""Argument checks shared across the package (no heavy imports: the evaluation harness uses them too)."""
from __future__ import annotations

import numbers
from typing import Any


def is_int(value: Any) -> bool:
    """An integer (numpy ints too), not a bool (``True`` is an int to Python) nor a float (would be truncated).

    >>> is_int(3), is_int(True), is_int(2.0)
    (True, False, False)
    """
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)
