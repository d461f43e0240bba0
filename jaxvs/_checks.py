"""Type checks of arguments and options: Python and NumPy scalars alike (``np.int64`` where
an integer is asked, ``np.float32`` where a number is), never ``bool``."""

from __future__ import annotations

import math

import numpy as np

SEED_MAX = 2**31 - 2  # seeds are uint32 PRNG keys; a study also uses seed + 1 (pixel noise)
# Runs of one study: below 2**31, so that every run index is an int32 (run i draws from
# fold_in(key, i)), and the study keeps the 9 metrics of every run in memory (72 bytes a run
# in float64: 7.2 GB at the bound).
RUNS_MAX = 10**8
# Runs of one chunk (or of one tuning batch): they are built and simulated at once, about
# 2 kB of scenario leaves a run on the host (2 GB at the bound) and their states on the device.
CHUNK_MAX = 2**20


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
