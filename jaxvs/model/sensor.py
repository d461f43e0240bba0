"""Camera timing and image formation of a real vision system (docs/model.md §11).

A frame taken at ``t_j = j / frame_rate`` is the true image of the object plus white Gaussian
noise of ``pixel_noise`` px (drawn per frame from ``fold_in(key, j)``), then, if ``quantize``,
rounded to whole pixels (half away from zero; straight-through gradient). It reaches the
controller ``latency`` s later, carrying the joint angles at its capture time. A frame whose
point lies outside the image (``|xi_1| <= W/2, |xi_2| <= H/2``, ``image_size = (W, H)`` px)
loses the object. Every field is an array leaf (vmappable); ``frame_rate = 0`` means a frame at
every evaluation (every control tick in sampled mode, every RK4 stage in the continuous loop),
``image_size = (inf, inf)`` an unbounded image. ``frame_rate`` and ``latency`` need a digital
controller (``Scenario.control_period > 0``).
"""

from __future__ import annotations
from jax.typing import ArrayLike

import jax
import jax.numpy as jnp

from .._pytree import array_field, pytree_dataclass


@pytree_dataclass
class Sensor:
    """``frame_rate`` (Hz, 0: every evaluation), ``latency`` (s), ``pixel_noise`` (px, std),
    ``quantize`` (0 or 1), ``image_size`` (2,) px (W, H)."""

    frame_rate: ArrayLike = 0.0
    latency: ArrayLike = 0.0
    pixel_noise: ArrayLike = 0.0
    quantize: ArrayLike = 0.0
    image_size: ArrayLike = array_field((float("inf"), float("inf")))

    SHAPES = {"image_size": (2,)}
    RULES = {"image_size": "positive", "frame_rate": "nonnegative", "latency": "nonnegative",
             "pixel_noise": "nonnegative"}
    INFINITE = ("image_size",)  # +inf: unbounded


def round_half_away(x):
    """Nearest whole number, halves away from zero."""
    return jnp.sign(x) * jnp.floor(jnp.abs(x) + 0.5)


def quantize_terms(on, xi):
    """``xi`` (pair, px) rounded to whole pixels where ``on`` (straight-through gradient:
    ``x + stop_gradient(round(x) - x)``)."""
    return tuple(jnp.where(on > 0, x + jax.lax.stop_gradient(round_half_away(x) - x), x)
                 for x in xi)


def in_view_terms(half_w, half_h, xi):
    """True where the image point ``xi`` (pair, px) lies inside the image."""
    return (jnp.abs(xi[0]) <= half_w) & (jnp.abs(xi[1]) <= half_h)
