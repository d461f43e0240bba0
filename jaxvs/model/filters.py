"""Second-order estimator of the object velocity (paper eq. 13; docs/model.md §4).

    v_o_hat = b0 p / (p² + b1 p + b0) s_o,     dv_o_hat/dt = b0 p² / (p² + b1 p + b0) s_o

realised as ``z'' = b0 (s_o_meas - z) - b1 z'`` with ``v_o_hat = z'`` and
``dv_o_hat/dt = z''``. The paper's ``b0 = 4e4, b1 = 400`` give a double pole at -200 rad/s.
"""

from __future__ import annotations

import numpy as np


def velocity_filter_accel(b0, b1, s_meas, z, dz):
    """``z'' = b0 (s_meas - z) - b1 z'`` for one coordinate (or equally shaped arrays)."""
    return b0 * (s_meas - z) - b1 * dz


def velocity_filter_poles(b0, b1, xp=np):
    """Poles of ``p² + b1 p + b0`` (complex, shape ``(..., 2)``), for step-size checks;
    ``xp`` is ``numpy`` (concrete values) or ``jax.numpy`` (traced values)."""
    b0, b1 = xp.asarray(b0, dtype=float), xp.asarray(b1, dtype=float)
    disc = xp.sqrt((b1 * b1 - 4.0 * b0).astype(complex))
    return xp.stack([(-b1 + disc) / 2.0, (-b1 - disc) / 2.0], -1)
