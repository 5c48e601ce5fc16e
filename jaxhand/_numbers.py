"""Scalar arguments: what counts as a real number or an integer for an option (NumPy's scalars
do, ``True`` does not). No JAX here, so modules that need none (file writers, the scan
simulator) can check their options without importing it."""

from __future__ import annotations

import numbers

import numpy as np


def is_real_number(x) -> bool:
    """A real scalar, Python's or NumPy's, and not a bool (``True`` is 1 to Python, never a size
    or a tolerance to a caller)."""
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def is_integer(x) -> bool:
    """An integer scalar, Python's or NumPy's, and not a bool."""
    return isinstance(x, numbers.Integral) and not isinstance(x, (bool, np.bool_))
