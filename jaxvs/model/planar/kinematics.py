"""The planar n-link arm's kinematics in component form (docs/model.md §1, §14): the
trigonometry of the absolute angles (:class:`ArmTrig`), the running sums between joint and
absolute angles, the tip ``p(q) = sum_i l_i [sin phi_i, -cos phi_i]``, the camera angle and the
tip Jacobian."""

from __future__ import annotations

from typing import NamedTuple

from ..._speed import sincos

class ArmTrig(NamedTuple):
    """Sines ``s`` and cosines ``c`` of the absolute angles ``phi_i = q1 + ... + q_i``
    (n-tuples); the camera angle is ``phi_n``: ``(c[-1], s[-1])``."""

    s: tuple
    c: tuple


def cumulative(x):
    """``S x``: running sums ``(x1, x1 + x2, ...)`` (joint to absolute angles or rates)."""
    out, acc = [], None
    for v in x:
        acc = v if acc is None else acc + v
        out.append(acc)
    return tuple(out)


def reverse_cumulative(z):
    """``S^T z``: ``(z1 + ... + zn, ..., zn)`` (absolute-angle torques to joint torques)."""
    out, acc = [], None
    for v in reversed(z):
        acc = v if acc is None else acc + v
        out.append(acc)
    return tuple(reversed(out))


def differences(x):
    """``S^-1 x``: ``(x1, x2 - x1, ...)`` (absolute to joint rates or accelerations)."""
    return (x[0],) + tuple(x[i] - x[i - 1] for i in range(1, len(x)))


def arm_trig(q) -> ArmTrig:
    """:class:`ArmTrig` of the joint angles ``q`` (n-tuple, rad), with
    :func:`jaxvs._speed.fastmath.sincos` (``jnp.sin``/``cos`` in float64)."""
    sc = [sincos(phi) for phi in cumulative(q)]
    return ArmTrig(tuple(a for a, _ in sc), tuple(b for _, b in sc))


def relative(tr: ArmTrig, a: int, b: int):
    """``(cos(phi_a - phi_b), sin(phi_a - phi_b))`` (0-based link indices)."""
    return (tr.c[a] * tr.c[b] + tr.s[a] * tr.s[b], tr.s[a] * tr.c[b] - tr.c[a] * tr.s[b])


def end_effector_terms(l, tr: ArmTrig):
    """Tip ``p(q) = sum_i l_i [sin phi_i, -cos phi_i]`` as a pair (m)."""
    px = sum(l[i] * tr.s[i] for i in range(len(l)))
    py = -sum(l[i] * tr.c[i] for i in range(len(l)))
    return px, py


def camera_angle_terms(tr: ArmTrig):
    """``(cos phi, sin phi)`` of the camera angle ``phi = phi_n``."""
    return tr.c[-1], tr.s[-1]


def tip_jacobian_terms(l, tr: ArmTrig):
    """Columns of ``dp/dq`` (m/rad): an n-tuple of pairs, column ``i`` =
    ``sum_{k>=i} l_k [cos phi_k, sin phi_k]``."""
    x = reverse_cumulative([l[k] * tr.c[k] for k in range(len(l))])
    y = reverse_cumulative([l[k] * tr.s[k] for k in range(len(l))])
    return tuple(zip(x, y))
