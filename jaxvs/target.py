"""The moving object's path in the work plane (paper Sec. 6; SPEC §4)."""

from __future__ import annotations

import jax.numpy as jnp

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


def pair(v):
    """``(v[..., 0], v[..., 1])`` of a (..., 2) array; a 2-tuple is returned as it is."""
    return tuple(v) if isinstance(v, tuple) else (v[..., 0], v[..., 1])


def position_terms(path: CirclePath, t):
    """Object position ``(x, y)`` at time ``t`` (s); ``path.center`` may be a 2-tuple."""
    a = path.omega * t + path.phase
    cx, cy = pair(path.center)
    return cx + path.radius * jnp.cos(a), cy + path.radius * jnp.sin(a)


def position(path: CirclePath, t):
    """Object position ``s_o(t)``, shape ``(..., 2)`` (m)."""
    return jnp.stack(jnp.broadcast_arrays(*position_terms(path, t)), -1)
