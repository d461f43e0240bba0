"""Sine and cosine together, vectorisable (a speed device, not part of the model).

Inside a large fusion, XLA's CPU code for float32 ``jnp.sin`` costs about five times the
polynomial used here (10 ns against 1.8 ns per element in a chain of ten;
``docs/history/speed_work.md``, "what was tried"; docs/model.md §8.2).
:func:`sincos` reduces the argument once by ``pi/2`` (Cody–Waite, three parts) and evaluates
the minimax polynomials of Cephes' ``sinf``/``cosf`` in plain multiply-adds, which XLA fuses
and vectorises over runs. float64 (and any other dtype) keeps ``jnp.sin``/``jnp.cos``.

Deleting it: return ``jnp.sin(x), jnp.cos(x)`` from :func:`sincos`; float32 results change
by rounding only (``tests/test_speed.py`` bounds the error at 1.2e-7).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# pi/2 in three float32 parts (Cephes sinf.c DP1..DP3 times 2): exact products with |j| < 2^13
_PIO2 = (np.float32(1.5703125), np.float32(4.837512969970703125e-4),
         np.float32(7.54978995489188216e-8))
_S = (np.float32(-1.6666654611e-1), np.float32(8.3321608736e-3), np.float32(-1.9515295891e-4))
_C = (np.float32(4.166664568298827e-2), np.float32(-1.388731625493765e-3),
      np.float32(2.443315711809948e-5))



def sincos(x):
    """``(sin x, cos x)`` elementwise. float32: within 1.2e-7 of the exact values for
    ``|x|`` <= 100 rad (``tests/test_fastpath.py``); the three-part reduction holds to
    ``|x|`` ~ 8000 rad, beyond which the error grows with ``|x|``."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.sin(x), jnp.cos(x)
    j = jnp.round(x * np.float32(2 / np.pi))
    r = ((x - j * _PIO2[0]) - j * _PIO2[1]) - j * _PIO2[2]
    r2 = r * r
    s = r + r * r2 * (_S[0] + r2 * (_S[1] + r2 * _S[2]))
    c = 1.0 - 0.5 * r2 + r2 * r2 * (_C[0] + r2 * (_C[1] + r2 * _C[2]))
    q = j.astype(jnp.int32)
    odd = (q & 1) == 1
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    sin = jnp.where((q & 2) == 2, -sin, sin)
    cos = jnp.where(((q + 1) & 2) == 2, -cos, cos)
    return sin, cos
