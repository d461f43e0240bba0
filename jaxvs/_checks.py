"""Type checks of arguments and options: Python and NumPy scalars alike (``np.int64`` where
an integer is asked, ``np.float32`` where a number is), never ``bool``."""

from __future__ import annotations

import math

import numpy as np

SEED_MAX = 2**31 - 2  # seeds are uint32 PRNG keys; a study also uses seed + 1 (pixel noise)


def is_integer(v) -> bool:
    """An integer: ``int`` or a NumPy integer scalar, not ``bool``."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def is_number(v) -> bool:
    """A real number: ``int``, ``float`` or a NumPy integer or floating scalar, not
    ``bool``."""
    return (isinstance(v, (int, float, np.integer, np.floating))
            and not isinstance(v, (bool, np.bool_)))


def is_finite_number(v) -> bool:
    """A finite real number (:func:`is_number`)."""
    return is_number(v) and math.isfinite(float(v))
