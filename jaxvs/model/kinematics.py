"""Forward kinematics of the planar 2-link arm (docs/model.md §1).

``q1`` is measured from the downward vertical, ``q2`` relative to link 1; the end effector
(the camera) is at ``p(q) = [l1 sin q1 + l2 sin(q1+q2), -l1 cos q1 - l2 cos(q1+q2)]``.
"""

from __future__ import annotations
from jax import Array

from typing import NamedTuple

import jax.numpy as jnp

from .._speed import sincos


class Trig(NamedTuple):
    """Sines and cosines of ``q1``, ``q2`` and ``phi = q1 + q2`` (the camera angle)."""

    s1: Array
    c1: Array
    s2: Array
    c2: Array
    s12: Array
    c12: Array


def trig(q1, q2, xp=jnp) -> Trig:
    """:class:`Trig` of the joint angles (scalars or equally shaped arrays, rad); ``xp`` is
    ``jax.numpy`` or, for float64 host-side checks, ``numpy``."""
    if xp is not jnp:
        return Trig(xp.sin(q1), xp.cos(q1), xp.sin(q2), xp.cos(q2), xp.sin(q1 + q2),
                    xp.cos(q1 + q2))
    s1, c1 = sincos(q1)
    s2, c2 = sincos(q2)
    s12, c12 = sincos(q1 + q2)
    return Trig(s1, c1, s2, c2, s12, c12)


def end_effector_terms(l1, l2, tr: Trig):
    """``p(q)`` as a pair ``(px, py)`` (m)."""
    return l1 * tr.s1 + l2 * tr.s12, -l1 * tr.c1 - l2 * tr.c12


def end_effector(plant, q):
    """End-effector (= camera) position ``p(q)``, shape ``(..., 2)`` (m)."""
    return jnp.stack(end_effector_terms(plant.l1, plant.l2, trig(q[..., 0], q[..., 1])), -1)
