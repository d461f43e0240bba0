"""The moving object's path in the work plane (paper Sec. 6; docs/model.md §4).

A path is an object with its own methods (:class:`Path`): the closed loop asks it for the
object's position and never which kind it holds. Two kinds ship: the paper's
:class:`CirclePath` and a back-and-forth :class:`LinePath` (contour tracking along a wall). A
path of your own is a :func:`~jaxvs._pytree.pytree_dataclass` subclass of :class:`Path` with
:meth:`Path.position_terms`.
"""

from __future__ import annotations
from jax.typing import ArrayLike

import jax.numpy as jnp
import numpy as np

from .._pytree import array_field, pairs, pytree_dataclass
from .._speed import sincos


class Path:
    """The interface of an object path. ``center`` (2,) m is the path's reference point (the
    studies sample it; the loop reads it as a pair of components, :meth:`loop`)."""

    #: vector leaves (2,) the loop reads as pairs of components
    VECTORS = ("center",)
    SHAPES = {"center": (2,)}  # one run's shapes (jaxvs.sim.fields); the rest scalars
    KIND = "path"  # the name a record gives the kind

    def loop(self) -> "Path":
        """This path in the loop's form: its vector leaves as pairs of components (one
        contiguous array each under ``vmap``)."""
        return self.replace(**{k: pairs(jnp.asarray(getattr(self, k))) for k in self.VECTORS})

    def position_terms(self, t):
        """Object position ``(x, y)`` (m, a pair) at time ``t`` (s), on the loop form."""
        raise NotImplementedError

    def position(self, t):
        """Object position ``s_o(t)``, shape ``(..., 2)`` (m)."""
        xy = self.loop().position_terms(t)
        return jnp.stack(jnp.broadcast_arrays(*xy), -1)

    def position_np(self, t):
        """``s_o(t)`` (..., 2) m in float64 NumPy (host-side checks; ``t`` broadcasts
        against the leaves' batch axes)."""
        raise NotImplementedError


@pytree_dataclass
class CirclePath(Path):
    """``s_o(t) = center + radius [cos(omega t + phase), sin(omega t + phase)]``.

    ``center`` (2,) m **[chosen: (0.5, -0.45)]**, ``radius`` m, ``omega`` rad/s, ``phase`` rad.
    """

    center: ArrayLike = array_field((0.5, -0.45))
    radius: ArrayLike = 0.2
    omega: ArrayLike = 1.05
    phase: ArrayLike = 0.0

    KIND = "circle"
    RULES = {"radius": "nonnegative"}

    def position_terms(self, t):
        return position_terms(self.center, self.radius, self.omega, self.phase, t)

    def position_np(self, t):
        a = np.asarray(self.omega, np.float64) * t + np.asarray(self.phase, np.float64)
        r = np.asarray(self.radius, np.float64)[..., None]
        return np.asarray(self.center, np.float64) + r * np.stack([np.cos(a), np.sin(a)], -1)


@pytree_dataclass
class LinePath(Path):
    """**[chosen form]** A back-and-forth stroke ``s_o(t) = center + amplitude sin(omega t +
    phase) u`` along the unit vector ``u = direction / |direction|`` (m, rad/s, rad):
    ``amplitude`` is half the stroke. :func:`line_path` builds one."""

    VECTORS = ("center", "direction")
    SHAPES = {"center": (2,), "direction": (2,)}
    KIND = "line"
    RULES = {"amplitude": "nonnegative", "direction": "direction"}

    center: ArrayLike = array_field((0.5, -0.45))
    direction: ArrayLike = array_field((1.0, 0.0))
    amplitude: ArrayLike = 0.2
    omega: ArrayLike = 1.05
    phase: ArrayLike = 0.0

    def position_terms(self, t):
        return line_position_terms(self.center, self.direction, self.amplitude, self.omega,
                                   self.phase, t)

    def position_np(self, t):
        u = np.asarray(self.direction, np.float64)
        u = u / np.hypot(u[..., :1], u[..., 1:])
        a = np.asarray(self.omega, np.float64) * t + np.asarray(self.phase, np.float64)
        s = np.asarray(self.amplitude, np.float64) * np.sin(a)
        return np.asarray(self.center, np.float64) + s[..., None] * u


def line_path(center, direction, amplitude, omega=1.05, phase=0.0) -> LinePath:
    """The :class:`LinePath` ``center + amplitude sin(omega t + phase) direction/|direction|``
    (m, rad/s, rad), float64 NumPy leaves."""
    f = lambda v: np.array(v, dtype=np.float64)  # noqa: E731
    return LinePath(center=f(center), direction=f(direction), amplitude=f(amplitude),
                    omega=f(omega), phase=f(phase))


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


def position(path: Path, t):
    """Object position ``s_o(t)`` on ``path``, shape ``(..., 2)`` (m)."""
    return path.position(t)
