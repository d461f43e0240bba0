"""The moving object's path in the work plane (paper Sec. 6; docs/model.md §4)."""

from __future__ import annotations

import jax.numpy as jnp

from .fastmath import sincos
from ._pytree import array_field, pytree_dataclass


@pytree_dataclass
class CirclePath:
    """``s_o(t) = center + radius [cos(omega t + phase), sin(omega t + phase)]``.

    ``center`` (2,) m **[chosen: (0.5, -0.45)]**, ``radius`` m, ``omega`` rad/s, ``phase`` rad.
    """

    center: object = array_field((0.5, -0.45))
    radius: object = 0.2
    omega: object = 1.05
    phase: object = 0.0


def position_terms(center, radius, omega, phase, t):
    """Object position ``(x, y)`` (m) at time ``t`` (s); ``center`` a pair."""
    s, c = sincos(omega * t + phase)
    return center[0] + radius * c, center[1] + radius * s


def position(path: CirclePath, t):
    """Object position ``s_o(t)``, shape ``(..., 2)`` (m)."""
    c = jnp.asarray(path.center)
    return jnp.stack(jnp.broadcast_arrays(*position_terms(
        (c[..., 0], c[..., 1]), path.radius, path.omega, path.phase, t)), -1)
