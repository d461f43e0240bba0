"""Fictitious force from the sensed obstacle distance (eq. 1) and the impedance filter
(eq. 10–11; docs/model.md §5)::

    refractory (obstacle avoidance):  F = k (|d| - r) d_hat  if |d| < r,  else 0
    attractive (contour tracking):    F = k (|d| - r) d_hat  always
    M_m xi_o'' + B_b xi_o' + K_k xi_o = -J_o F                       (eq. 10–11)

``d`` runs from the end effector to the nearest point of the obstacle, an object with its own
methods (:class:`Shape`): a circle (:class:`Obstacle`, the paper's) or a straight wall
(:class:`Wall`). The force's mode is a :class:`ForceMode`.
"""

from __future__ import annotations
from jax.typing import ArrayLike

import enum

import jax.numpy as jnp
import numpy as np

from .._pytree import array_field, pairs, pytree_dataclass

class ForceMode(str, enum.Enum):
    """How the fictitious force of eq. (1) acts (static ``Scenario.force_mode``; its string
    value is accepted wherever a mode is given):

    - ``REFRACTORY`` (``"refractory"``, the default): obstacle avoidance, a force only inside
      the r-zone;
    - ``ATTRACTIVE`` (``"attractive"``): contour tracking, the same law everywhere;
    - ``OFF`` (``"off"``): no force.
    """

    REFRACTORY = "refractory"
    ATTRACTIVE = "attractive"
    OFF = "off"

    __str__ = str.__str__
    __format__ = str.__format__

    def force_terms(self, r, stiffness, dist, ux, uy):
        """Workspace force ``F`` (eq. 1) given ``|d|`` and ``d_hat`` (a pair)."""
        if self is ForceMode.OFF:
            return jnp.zeros_like(dist), jnp.zeros_like(dist)
        mag = stiffness * (dist - r)
        if self is ForceMode.REFRACTORY:
            mag = jnp.where(dist < r, mag, 0.0)
        return mag * ux, mag * uy

    def equilibrium_np(self, shape: "Shape", s, kk):
        """Host-side: the points ``s`` (runs, k, 2) moved to the impedance filter's static
        equilibrium under this mode's force from the obstacle ``shape``
        (:meth:`Shape.equilibrium_np`; ``kk`` the mean impedance stiffness per run); ``OFF``
        leaves them where they are."""
        if self is ForceMode.OFF:
            return s
        return shape.equilibrium_np(s, self, kk)


FORCE_MODES = tuple(m.value for m in ForceMode)


class Shape:
    """The interface of an obstacle: its distance to the end effector and the force's
    direction (:meth:`distance_terms`), on the loop form (:meth:`loop`: vector leaves as
    pairs). Every obstacle has the activation distance ``r`` (m) and the force stiffness
    ``stiffness`` of eq. (1)."""

    VECTORS = ("center",)
    SHAPES = {"center": (2,)}  # one run's shapes (jaxvs.sim.fields); the rest scalars
    KIND = "obstacle"

    def loop(self):
        """This obstacle with its vector leaves as pairs of components."""
        return self.replace(**{k: pairs(jnp.asarray(getattr(self, k))) for k in self.VECTORS})

    def distance_terms(self, p):
        """``(|d|, d_hat_x, d_hat_y)`` at the end effector ``p`` (pair, m), loop form."""
        raise NotImplementedError

    def distance(self, p):
        """``(|d|, d_hat)``: the distance (m, ``(...)``) from an end effector at ``p`` (..., 2)
        m to the obstacle's surface and the unit vector towards it ``(..., 2)``."""
        p = jnp.asarray(p)
        dist, ux, uy = jnp.broadcast_arrays(*self.loop().distance_terms((p[..., 0], p[..., 1])))
        return dist, jnp.stack([ux, uy], -1)

    def distance_np(self, p):
        """``|d|`` (m) of end-effector positions ``p`` (..., 2) in float64 NumPy."""
        raise NotImplementedError

    def equilibrium_np(self, s, mode, kk):
        """Host-side: the points ``s`` (runs, k, 2) moved to the impedance filter's static
        equilibrium under the force (docs/model.md §5; ``kk`` the mean impedance stiffness per
        run). See :mod:`jaxvs.model.workspace`."""
        raise NotImplementedError


@pytree_dataclass
class Obstacle(Shape):
    """A circular obstacle (the paper's): ``center`` (2,) m, ``radius`` rho m **[chosen:
    0]**, activation distance ``r`` m, force stiffness ``stiffness`` k **[chosen: 300]**;
    ``d`` runs from the end effector to the nearest point of the disc."""

    center: ArrayLike = array_field((0.67, -0.6))
    radius: ArrayLike = 0.0
    r: ArrayLike = 0.1
    stiffness: ArrayLike = 300.0

    KIND = "circle"
    RULES = {"r": "positive", "radius": "nonnegative", "stiffness": "nonnegative"}

    def distance_terms(self, p):
        return obstacle_distance_terms(self.center, self.radius, p)

    def distance_np(self, p):
        c = np.asarray(self.center, np.float64)
        return np.linalg.norm(np.asarray(p, np.float64) - c, axis=-1) - np.asarray(
            self.radius, np.float64)

    def equilibrium_np(self, s, mode, kk):
        o = np.asarray(self.center, np.float64)[:, None, :]
        rho = np.asarray(self.radius, np.float64)[:, None]
        r = np.asarray(self.r, np.float64)[:, None]
        k = np.asarray(self.stiffness, np.float64)
        d = s - o
        dn = np.maximum(np.linalg.norm(d, axis=-1), 1e-12)
        a = dn - rho
        eq = a + (r - a) * (k / (k + kk))[:, None]
        moved = np.where(a < r, eq, a) if mode == ForceMode.REFRACTORY else eq
        return o + ((rho + moved) / dn)[..., None] * d


@pytree_dataclass
class Wall(Shape):
    """**[chosen form]** A straight wall: the line through ``center`` (2,) m perpendicular to
    ``normal`` (2,), which points from the wall into the free side (any non-zero length; it is
    normalised); ``|d|`` is the signed distance ``n_hat . (p - center)`` (negative behind the
    wall) and ``d_hat = -n_hat``. Activation distance ``r`` m, stiffness ``stiffness``."""

    VECTORS = ("center", "normal")
    SHAPES = {"center": (2,), "normal": (2,)}
    KIND = "wall"
    RULES = {"r": "positive", "stiffness": "nonnegative", "normal": "direction"}

    center: ArrayLike = array_field((0.5, -0.53))
    normal: ArrayLike = array_field((0.0, 1.0))
    r: ArrayLike = 0.1
    stiffness: ArrayLike = 300.0

    def distance_terms(self, p):
        return wall_distance_terms(self.center, self.normal, p)

    def distance_np(self, p):
        n = np.asarray(self.normal, np.float64)
        n = n / np.hypot(n[..., :1], n[..., 1:])
        return np.sum(n * (np.asarray(p, np.float64) - np.asarray(self.center, np.float64)),
                      -1)

    def equilibrium_np(self, s, mode, kk):
        n = np.asarray(self.normal, np.float64)
        n = (n / np.hypot(n[..., :1], n[..., 1:]))[:, None, :]
        o = np.asarray(self.center, np.float64)[:, None, :]
        r = np.asarray(self.r, np.float64)[:, None]
        k = np.asarray(self.stiffness, np.float64)
        a = np.sum(n * (s - o), -1)
        eq = a + (r - a) * (k / (k + kk))[:, None]
        moved = np.where(a < r, eq, a) if mode == ForceMode.REFRACTORY else eq
        return s + (moved - a)[..., None] * n


# --- stages of the closed loop (scalar form) --------------------------------------------------

def obstacle_distance_terms(center, radius, p):
    """``(|d|, d_hat_x, d_hat_y)``: distance (m) from the end effector at ``p`` (pair) to the
    surface of the obstacle (``center`` pair, ``radius``) and the unit vector towards it."""
    dx = center[0] - p[0]
    dy = center[1] - p[1]
    dc = jnp.sqrt(dx * dx + dy * dy)
    inv = 1.0 / dc
    return dc - radius, dx * inv, dy * inv


def wall_distance_terms(center, normal, p):
    """``(|d|, d_hat_x, d_hat_y)`` for a straight wall through ``center`` (pair) with normal
    ``normal`` (pair, towards the free side, normalised here): the signed distance
    ``n_hat . (p - center)`` (m) of the end effector at ``p`` and ``d_hat = -n_hat``."""
    inv = 1.0 / jnp.sqrt(normal[0] * normal[0] + normal[1] * normal[1])
    nx, ny = normal[0] * inv, normal[1] * inv
    return nx * (p[0] - center[0]) + ny * (p[1] - center[1]), -nx, -ny


def fictitious_force_terms(mode, r, stiffness, dist, ux, uy):
    """Workspace force ``F`` (eq. 1, N-like units of ``stiffness`` m) given ``|d|`` and
    ``d_hat``; ``mode`` (static) a :class:`ForceMode` or its string value."""
    return ForceMode(mode).force_terms(r, stiffness, dist, ux, uy)


def impedance_accel(Mm, Bb, Kk, f_img, xo, dxo):
    """``xi_o'' = (-F_img - B_b xi_o' - K_k xi_o) / M_m`` (eq. 10), elementwise per image axis."""
    return (-f_img - Bb * dxo - Kk * xo) / Mm


# --- public vector functions ------------------------------------------------------------------

def obstacle_distance(obstacle: Shape, p):
    """``(|d|, d_hat)``: the distance (m, ``(...)``; signed for a wall) from an end effector at
    ``p`` (..., 2) m to the obstacle's surface and the unit vector towards it ``(..., 2)``."""
    return obstacle.distance(p)


def fictitious_force(obstacle: Shape, mode, p):
    """Workspace force ``F`` (eq. 1) on an end effector at ``p`` (..., 2) m; ``(..., 2)``."""
    p = jnp.asarray(p)
    dist, ux, uy = obstacle.loop().distance_terms((p[..., 0], p[..., 1]))
    return jnp.stack(jnp.broadcast_arrays(*ForceMode(mode).force_terms(
        obstacle.r, obstacle.stiffness, dist, ux, uy)), -1)


def impedance_poles(Mm, Bb, Kk, xp=np):
    """Poles of ``M_m p² + B_b p + K_k`` per axis (complex, ``(..., 2, 2)``); ``xp`` as in
    :func:`jaxvs.model.filters.velocity_filter_poles`."""
    Mm, Bb, Kk = (xp.asarray(a, dtype=float) for a in (Mm, Bb, Kk))
    disc = xp.sqrt((Bb * Bb - 4.0 * Mm * Kk).astype(complex))
    return xp.stack([(-Bb + disc) / (2 * Mm), (-Bb - disc) / (2 * Mm)], -1)
