"""The moving object's path in the work plane (paper Sec. 6; docs/model.md §4)."""

from __future__ import annotations
from jax.typing import ArrayLike

import jax.numpy as jnp
import numpy as np

from .._pytree import array_field, pytree_dataclass, static_field
from .._speed import sincos

PATH_KINDS = ("circle", "line")


@pytree_dataclass
class CirclePath:
    """``s_o(t) = center + radius [cos(omega t + phase), sin(omega t + phase)]``.

    ``center`` (2,) m **[chosen: (0.5, -0.45)]**, ``radius`` m, ``omega`` rad/s, ``phase`` rad.

    ``kind`` (static): ``"circle"`` (default, the paper's path) or ``"line"`` **[chosen
    form]**, a back-and-forth stroke ``s_o(t) = center + radius sin(omega t + phase) u`` along
    the unit vector ``u = direction / |direction|`` (``radius`` is then the amplitude, half
    the stroke; :func:`line_path` builds one). ``direction`` (2,) is not used by a circle.
    """

    center: ArrayLike = array_field((0.5, -0.45))
    radius: ArrayLike = 0.2
    omega: ArrayLike = 1.05
    phase: ArrayLike = 0.0
    direction: ArrayLike = array_field((1.0, 0.0))
    kind: str = static_field(default="circle")


def line_path(center, direction, amplitude, omega=1.05, phase=0.0) -> CirclePath:
    """The ``kind="line"`` path ``center + amplitude sin(omega t + phase) direction/|direction|``
    (m, rad/s, rad), float64 NumPy leaves."""
    f = lambda v: np.array(v, dtype=np.float64)  # noqa: E731
    return CirclePath(center=f(center), radius=f(amplitude), omega=f(omega), phase=f(phase),
                      direction=f(direction), kind="line")


def position_terms(center, radius, omega, phase, t):
    """Object position ``(x, y)`` (m) at time ``t`` (s) on the circle; ``center`` a pair."""
    s, c = sincos(omega * t + phase)
    return center[0] + radius * c, center[1] + radius * s


def line_position_terms(center, direction, amplitude, omega, phase, t):
    """Object position ``(x, y)`` (m) at time ``t`` (s) on the line path; ``center`` and
    ``direction`` (normalised here) pairs."""
    s = amplitude * sincos(omega * t + phase)[0] / jnp.sqrt(
        direction[0] * direction[0] + direction[1] * direction[1])
    return center[0] + s * direction[0], center[1] + s * direction[1]


def position(path: CirclePath, t):
    """Object position ``s_o(t)``, shape ``(..., 2)`` (m)."""
    c = jnp.asarray(path.center)
    c = (c[..., 0], c[..., 1])
    if path.kind == "line":
        u = jnp.asarray(path.direction)
        xy = line_position_terms(c, (u[..., 0], u[..., 1]), path.radius, path.omega,
                                 path.phase, t)
    elif path.kind == "circle":
        xy = position_terms(c, path.radius, path.omega, path.phase, t)
    else:
        raise ValueError(f"path.kind must be one of {PATH_KINDS}, got {path.kind!r}")
    return jnp.stack(jnp.broadcast_arrays(*xy), -1)
