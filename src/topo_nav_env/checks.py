"""Input checks, one rule for every package: a number is Python's or numpy's of any width, or a
0-d array of one (never a bool), checked, named in the error, and kept as a Python int or float
(so both learner backends compute from the same float64). The worlds, the learners and the
application all import these (the worlds import no other package, so they live here)."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np


def as_real(value: Any) -> float | None:
    """`value` as a Python float when it is a real number (Python's or numpy's of any width, a
    0-d integer or float array; never a bool), else None. An integer too large for a float is
    an infinity (so a finiteness check refuses it)."""
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iuf":
        value = value[()]
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not real:
        return None
    try:
        return float(value)
    except OverflowError:  # an integer beyond a float's range
        return math.inf if value > 0 else -math.inf


def as_integer(value: Any) -> int | None:
    """`value` as a Python int when it is an integer (Python's, numpy's of any width, a 0-d
    integer array; never a bool), else None."""
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iu":
        value = value[()]
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        return None
    return int(value)


def check_real(name: str, value: Any) -> float:
    """`value` as a float (`as_real`), or a ValueError naming `name` when it is not a finite
    number (NaN passes every comparison: ``explore_start=nan`` would silently turn exploration
    off)."""
    number = as_real(value)
    if number is None or not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return number


def check_int(name: str, value: Any, minimum: int = 1) -> int:
    """`value` as a Python int >= `minimum` (`as_integer`), else a ValueError naming `name`."""
    number = as_integer(value)
    if number is None or number < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return number
