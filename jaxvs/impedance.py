"""Fictitious force from the sensed obstacle distance (eq. 1) and the impedance filter
(eq. 10–11; SPEC §5).

    refractory (obstacle avoidance):  F = k (|d| - r) d_hat  if |d| < r,  else 0
    attractive (contour tracking):    F = k (|d| - r) d_hat  always
    M_m xi_o'' + B_b xi_o' + K_k xi_o = -J_o F                       (eq. 10–11)

``d`` runs from the end effector to the nearest point of a circular obstacle.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._pytree import array_field, pytree_dataclass
from .target import pair

FORCE_MODES = ("refractory", "attractive", "off")


@pytree_dataclass
class Obstacle:
    """Circular obstacle: ``center`` (2,) m, ``radius`` rho m **[chosen: 0]**, activation
    distance ``r`` m, force stiffness ``stiffness`` k **[chosen: 300]**."""

    center: object = array_field((0.67, -0.6))
    radius: object = 0.0
    r: object = 0.1
    stiffness: object = 300.0


def obstacle_distance_terms(obstacle: Obstacle, px, py):
    """``(|d|, d_hat_x, d_hat_y)``: distance from ``(px, py)`` to the obstacle surface and the
    unit vector from the end effector towards the obstacle; ``obstacle.center`` may be a
    2-tuple."""
    cx, cy = pair(obstacle.center)
    dx = cx - px
    dy = cy - py
    dc = jnp.sqrt(dx * dx + dy * dy)
    inv = 1.0 / dc
    return dc - obstacle.radius, dx * inv, dy * inv


def fictitious_force_terms(obstacle: Obstacle, mode: str, dist, ux, uy):
    """Workspace force ``F`` (eq. 1) given ``|d|`` and ``d_hat``; ``mode`` is static."""
    if mode == "off":
        return jnp.zeros_like(dist), jnp.zeros_like(dist)
    mag = obstacle.stiffness * (dist - obstacle.r)
    if mode == "refractory":
        mag = jnp.where(dist < obstacle.r, mag, 0.0)
    elif mode != "attractive":
        raise ValueError(f"force_mode must be one of {FORCE_MODES}, got {mode!r}")
    return mag * ux, mag * uy


def impedance_accel(Mm, Bb, Kk, f_img, xo, dxo):
    """``xi_o'' = (-F_img - B_b xi_o' - K_k xi_o) / M_m`` for one image axis."""
    return (-f_img - Bb * dxo - Kk * xo) / Mm


def impedance_poles(Mm, Bb, Kk):
    """Poles of ``M_m p² + B_b p + K_k`` per axis (complex, ``(..., 2, 2)``)."""
    Mm, Bb, Kk = (np.asarray(a, dtype=float) for a in (Mm, Bb, Kk))
    disc = np.sqrt((Bb * Bb - 4.0 * Mm * Kk).astype(complex))
    return np.stack([(-Bb + disc) / (2 * Mm), (-Bb - disc) / (2 * Mm)], -1)
