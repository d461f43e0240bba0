"""Fictitious force from the sensed obstacle distance (eq. 1) and the impedance filter
(eq. 10–11; docs/model.md §5)::

    refractory (obstacle avoidance):  F = k (|d| - r) d_hat  if |d| < r,  else 0
    attractive (contour tracking):    F = k (|d| - r) d_hat  always
    M_m xi_o'' + B_b xi_o' + K_k xi_o = -J_o F                       (eq. 10–11)

``d`` runs from the end effector to the nearest point of the obstacle: a circle (the default)
or a straight wall (``Obstacle.kind = "wall"``).
"""

from __future__ import annotations
from jax.typing import ArrayLike

import jax.numpy as jnp
import numpy as np

from .._pytree import array_field, pytree_dataclass, static_field

FORCE_MODES = ("refractory", "attractive", "off")
OBSTACLE_KINDS = ("circle", "wall")


@pytree_dataclass
class Obstacle:
    """The obstacle: ``center`` (2,) m, ``radius`` rho m **[chosen: 0]**, activation distance
    ``r`` m, force stiffness ``stiffness`` k **[chosen: 300]**.

    ``kind`` (static) picks the shape: ``"circle"`` (default), a disc of radius ``radius``
    round ``center``; ``"wall"`` **[chosen form]**, the straight line through ``center``
    perpendicular to ``normal`` (2,), which points from the wall into the free side (any
    non-zero length; it is normalised). For a wall ``|d|`` is the signed distance
    ``n_hat . (p - center)`` (negative behind the wall) and ``d_hat = -n_hat``; ``radius``
    must be 0. ``normal`` is not used by a circle.
    """

    center: ArrayLike = array_field((0.67, -0.6))
    radius: ArrayLike = 0.0
    r: ArrayLike = 0.1
    stiffness: ArrayLike = 300.0
    normal: ArrayLike = array_field((0.0, 1.0))
    kind: str = static_field(default="circle")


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


def fictitious_force_terms(mode: str, r, stiffness, dist, ux, uy):
    """Workspace force ``F`` (eq. 1, N-like units of ``stiffness`` m) given ``|d|`` and
    ``d_hat``; ``mode`` is static."""
    if mode == "off":
        return jnp.zeros_like(dist), jnp.zeros_like(dist)
    mag = stiffness * (dist - r)
    if mode == "refractory":
        mag = jnp.where(dist < r, mag, 0.0)
    elif mode != "attractive":
        raise ValueError(f"force_mode must be one of {FORCE_MODES}, got {mode!r}")
    return mag * ux, mag * uy


def impedance_accel(Mm, Bb, Kk, f_img, xo, dxo):
    """``xi_o'' = (-F_img - B_b xi_o' - K_k xi_o) / M_m`` (eq. 10), elementwise per image axis."""
    return (-f_img - Bb * dxo - Kk * xo) / Mm


# --- public vector functions ------------------------------------------------------------------

def _distance_terms(obstacle: Obstacle, p):
    c, p = jnp.asarray(obstacle.center), jnp.asarray(p)
    c, p = (c[..., 0], c[..., 1]), (p[..., 0], p[..., 1])
    if obstacle.kind == "wall":
        n = jnp.asarray(obstacle.normal)
        return wall_distance_terms(c, (n[..., 0], n[..., 1]), p)
    if obstacle.kind != "circle":
        raise ValueError(f"obstacle.kind must be one of {OBSTACLE_KINDS}, got {obstacle.kind!r}")
    return obstacle_distance_terms(c, obstacle.radius, p)


def obstacle_distance(obstacle: Obstacle, p):
    """``(|d|, d_hat)``: the distance (m, ``(...)``; signed for a wall) from an end effector at
    ``p`` (..., 2) m to the obstacle's surface and the unit vector towards it ``(..., 2)``."""
    dist, ux, uy = jnp.broadcast_arrays(*_distance_terms(obstacle, p))
    return dist, jnp.stack([ux, uy], -1)


def fictitious_force(obstacle: Obstacle, mode: str, p):
    """Workspace force ``F`` (eq. 1) on an end effector at ``p`` (..., 2) m; ``(..., 2)``."""
    dist, ux, uy = _distance_terms(obstacle, p)
    return jnp.stack(jnp.broadcast_arrays(*fictitious_force_terms(
        mode, obstacle.r, obstacle.stiffness, dist, ux, uy)), -1)


def impedance_poles(Mm, Bb, Kk, xp=np):
    """Poles of ``M_m p² + B_b p + K_k`` per axis (complex, ``(..., 2, 2)``); ``xp`` as in
    :func:`jaxvs.model.filters.velocity_filter_poles`."""
    Mm, Bb, Kk = (xp.asarray(a, dtype=float) for a in (Mm, Bb, Kk))
    disc = xp.sqrt((Bb * Bb - 4.0 * Mm * Kk).astype(complex))
    return xp.stack([(-Bb + disc) / (2 * Mm), (-Bb - disc) / (2 * Mm)], -1)
