"""Rigid-body dynamics of the planar 2-link arm (paper eq. 2, Sec. 6, Table I; docs/model.md §2).

``H(q) q'' + C(q, q') q' + g(q) = tau`` with ``q1`` measured from the downward vertical and
``q2`` relative to link 1. The dynamics are linear in the 7 parameters (Property 3.2)

    theta = [m1 lc1², m1 lc1, m2 lc2², m2 lc2, m2, I1, I2]

so every function here is written once in terms of ``theta`` (true or estimated) and the known
``l1`` and gravity. The ``_terms`` helpers work on scalars (or equally shaped arrays), which is
the form the closed loop uses; the public functions assemble matrices from them.
"""

from __future__ import annotations
from jax.typing import ArrayLike

import jax.numpy as jnp

from .._pytree import array_field, pytree_dataclass
from .kinematics import trig
from .robot import Arm, stack
from .robot import hcg as hcg  # noqa: F401 (H, C, g of any arm, public here)


@pytree_dataclass
class Plant(Arm):
    """True physical parameters of the arm (Table I). SI units: m, kg, kg m², m/s².

    ``payload`` is a point mass (kg) at the tip of link 2 (distance ``l2`` from joint 2); it is
    folded into the link-2 mass, centre of gravity and inertia by :func:`effective_link2`.
    ``payload_step`` (kg) is added to it at ``payload_time`` (s). Joint friction
    ``F_v q' + F_c tanh(q' / 0.01)`` with ``friction_viscous`` (2,) N m s/rad and
    ``friction_coulomb`` (2,) N m (docs/model.md §11). Payload step and friction act on the
    true plant only: the controller's model is ``theta_hat``.
    """

    m1: ArrayLike = 23.9
    m2: ArrayLike = 4.44
    lc1: ArrayLike = 0.091
    lc2: ArrayLike = 0.105
    I1: ArrayLike = 1.27
    I2: ArrayLike = 0.24
    l1: ArrayLike = 0.45
    l2: ArrayLike = 0.55
    gravity: ArrayLike = 9.81
    payload: ArrayLike = 0.0
    payload_step: ArrayLike = 0.0
    payload_time: ArrayLike = 0.0
    friction_viscous: ArrayLike = array_field((0.0, 0.0))
    friction_coulomb: ArrayLike = array_field((0.0, 0.0))

    SHAPES = {"friction_viscous": (2,), "friction_coulomb": (2,)}  # the rest scalars
    # value rules of jaxvs.sim.validation: > 0, >= 0
    RULES = {**{k: "positive" for k in ("m1", "m2", "lc1", "lc2", "I1", "I2", "l1", "l2")},
             **{k: "nonnegative" for k in ("gravity", "payload", "payload_step",
                                           "payload_time", "friction_viscous",
                                           "friction_coulomb")}}

    @property
    def n(self) -> int:
        """Number of joints: 2."""
        return 2

    @property
    def n_params(self) -> int:
        """Length of ``theta``: 7 (Sec. 6)."""
        return 7

    def theta_terms(self):
        """The 7 components of ``theta`` (:func:`theta_components`)."""
        return theta_components(self)

    def theta_step_terms(self):
        """The 7 components after the payload step (:func:`theta_after_step`)."""
        return theta_after_step(self)

    def model(self):
        """The closed-form :class:`~jaxvs.model.two_link.TwoLinkModel` (``l1``, ``l2``,
        gravity)."""
        from .two_link import TwoLinkModel  # lazy: it imports this module
        return TwoLinkModel(l1=self.l1, l2=self.l2, g=self.gravity)

    def link_lengths(self):
        """``(l1, l2)`` stacked, ``(..., 2)`` m."""
        return stack((self.l1, self.l2))


def effective_link2(plant: Plant):
    """Link 2 with the tip payload folded in: ``(m2', lc2', I2')`` about the new centre."""
    mp = plant.payload
    m2 = plant.m2 + mp
    lc2 = (plant.m2 * plant.lc2 + mp * plant.l2) / m2
    # Inertia about joint 2 is conserved: m2 lc2² + I2 + mp l2² = m2' lc2'² + I2'.
    I2 = plant.I2 + plant.m2 * plant.lc2**2 + mp * plant.l2**2 - m2 * lc2**2
    return m2, lc2, I2


def theta_components(plant: Plant):
    """The 7 components of ``theta`` (Sec. 6) as a tuple, in the plant's own array type."""
    m2, lc2, I2 = effective_link2(plant)
    m1, lc1 = plant.m1, plant.lc1
    return m1 * lc1**2, m1 * lc1, m2 * lc2**2, m2 * lc2, m2, plant.I1, I2


def theta_after_step(plant: Plant):
    """The 7 components of ``theta`` once ``payload_step`` has been added (t >= payload_time)."""
    return theta_components(plant.replace(payload=plant.payload + plant.payload_step))


FRICTION_SCALE = 0.01  # rad/s: width of the tanh that smooths Coulomb friction


def friction_terms(Fv, Fc, dq):
    """Joint friction torques ``F_v q' + F_c tanh(q' / 0.01)`` (N m), pairs ``Fv``, ``Fc``,
    ``dq`` (docs/model.md §11)."""
    return tuple(Fv[i] * dq[i] + Fc[i] * jnp.tanh(dq[i] / FRICTION_SCALE) for i in range(2))


def friction(plant: Plant, dq):
    """Joint friction torques of the true plant, ``(..., 2)`` N m."""
    fv, fc = jnp.asarray(plant.friction_viscous), jnp.asarray(plant.friction_coulomb)
    f = friction_terms((fv[..., 0], fv[..., 1]), (fc[..., 0], fc[..., 1]), (dq[..., 0], dq[..., 1]))
    return jnp.stack(jnp.broadcast_arrays(*f), -1)


def theta_from_plant(plant):
    """The true parameter vector ``theta`` of an arm (:meth:`jaxvs.model.robot.Arm.theta`):
    the paper's 7 (Sec. 6), shape ``(..., 7)``, for a :class:`Plant`; the ``(..., 3n)`` vector
    of a :class:`jaxvs.PlanarArm` (docs/model.md §14,
    :func:`jaxvs.model.planar.params.theta_from_arm`)."""
    return plant.theta()


# --- scalar-form terms (shared by the public matrices and the closed loop) ------------------

def inertia_terms(th, l1, c2):
    """``(H11, H12, H22)`` of eq. (2) from ``theta`` components ``th`` (a 7-sequence)."""
    h22 = th[2] + th[6]
    h12 = h22 + l1 * c2 * th[3]
    h11 = th[0] + th[5] + l1 * l1 * th[4] + 2.0 * l1 * c2 * th[3] + h22
    return h11, h12, h22


def coriolis_h(th, l1, s2):
    """``h = m2 l1 lc2 sin q2``; ``C = [[-h q2', -h (q1' + q2')], [h q1', 0]]`` (docs/model.md
    §2)."""
    return l1 * s2 * th[3]


def gravity_terms(th, l1, g, s1, s12):
    """``(g1, g2)`` of eq. (2)."""
    g2 = th[3] * g * s12
    g1 = (th[1] + l1 * th[4]) * g * s1 + g2
    return g1, g2


def regressor_terms(l1, g, s1, c2, s2, s12, dq1, dq2, qa1, qa2, qb1, qb2):
    """Non-zero entries of ``Y(q, q', qa, qb)`` with ``Y theta = H qa + C qb + g`` (Property 3.2).

    Returns ``(row1, row2)``: ``row1`` has all 7 entries, ``row2`` the entries of columns
    3, 4 and 7 (columns 1, 2, 5, 6 of row 2 are zero). Columns 1 and 6 are equal.
    """
    qa12 = qa1 + qa2
    y11 = qa1
    y12 = g * s1
    y13 = qa12
    y14 = l1 * (c2 * (2.0 * qa1 + qa2) - s2 * (dq2 * qb1 + (dq1 + dq2) * qb2)) + g * s12
    y15 = l1 * (l1 * qa1 + g * s1)
    y24 = l1 * (c2 * qa1 + s2 * dq1 * qb1) + g * s12
    return (y11, y12, y13, y14, y15, y11, y13), (y13, y24, y13)


def regressor_apply(row1, row2, th):
    """``Y theta`` for the sparse rows of :func:`regressor_terms`."""
    y1 = sum(row1[i] * th[i] for i in range(7))
    y2 = row2[0] * th[2] + row2[1] * th[3] + row2[2] * th[6]
    return y1, y2


def regressor_transpose_apply(row1, row2, v1, v2):
    """``Y^T v`` (7 components) for the sparse rows of :func:`regressor_terms`."""
    out = [r * v1 for r in row1]
    out[2] = out[2] + row2[0] * v2
    out[3] = out[3] + row2[1] * v2
    out[6] = out[6] + row2[2] * v2
    return out


def forward_dynamics_terms(th, l1, g, tr, dq, tau):
    """``q'' = H^-1 (tau - C q' - g)`` (eq. 2) as a pair (rad/s²), from ``theta`` components
    ``th``, the :class:`~jaxvs.model.kinematics.Trig` ``tr`` of ``q`` and pairs ``dq``, ``tau``."""
    dq1, dq2 = dq
    h11, h12, h22 = inertia_terms(th, l1, tr.c2)
    h = coriolis_h(th, l1, tr.s2)
    g1, g2 = gravity_terms(th, l1, g, tr.s1, tr.s12)
    r1 = tau[0] + h * (dq2 * dq1 + (dq1 + dq2) * dq2) - g1
    r2 = tau[1] - h * dq1 * dq1 - g2
    i11, i12, _, i22, _ = inverse2(h11, h12, h12, h22)
    return i11 * r1 + i12 * r2, i12 * r1 + i22 * r2


def inverse2(a11, a12, a21, a22):
    """Inverse of a 2×2 matrix by the adjugate; returns ``(i11, i12, i21, i22, det)``."""
    det = a11 * a22 - a12 * a21
    inv = 1.0 / det
    return a22 * inv, -a12 * inv, -a21 * inv, a11 * inv, det


# --- public matrices --------------------------------------------------------------------------

def _unstack(th):
    return [th[..., i] for i in range(7)]


def inertia(plant: Plant, q):
    """Inertia matrix ``H(q)``, shape ``(..., 2, 2)`` (kg m²)."""
    th = _unstack(theta_from_plant(plant))
    h11, h12, h22 = jnp.broadcast_arrays(*inertia_terms(th, plant.l1, jnp.cos(q[..., 1])))
    return jnp.stack([jnp.stack([h11, h12], -1), jnp.stack([h12, h22], -1)], -2)


def coriolis(plant: Plant, q, dq):
    """Coriolis/centripetal matrix ``C(q, q')`` in Christoffel form, ``(..., 2, 2)``."""
    th = _unstack(theta_from_plant(plant))
    h = coriolis_h(th, plant.l1, jnp.sin(q[..., 1]))
    dq1, dq2 = dq[..., 0], dq[..., 1]
    return jnp.stack([jnp.stack([-h * dq2, -h * (dq1 + dq2)], -1),
                      jnp.stack([h * dq1, jnp.zeros_like(h * dq1)], -1)], -2)


def gravity(plant: Plant, q):
    """Gravity torque vector ``g(q)``, shape ``(..., 2)`` (N m)."""
    th = _unstack(theta_from_plant(plant))
    g1, g2 = gravity_terms(th, plant.l1, plant.gravity, jnp.sin(q[..., 0]),
                           jnp.sin(q[..., 0] + q[..., 1]))
    return jnp.stack(jnp.broadcast_arrays(g1, g2), -1)


def regressor(plant: Plant, q, dq, qa, qb):
    """Regressor ``Y(q, q', qa, qb)``, shape ``(..., 2, 7)``; uses only the known ``l1`` and
    gravity."""
    q1, q2 = q[..., 0], q[..., 1]
    row1, row2 = regressor_terms(plant.l1, plant.gravity, jnp.sin(q1), jnp.cos(q2), jnp.sin(q2),
                                 jnp.sin(q1 + q2), dq[..., 0], dq[..., 1], qa[..., 0], qa[..., 1],
                                 qb[..., 0], qb[..., 1])
    zero = jnp.zeros_like(row1[0])
    r2 = [zero, zero, row2[0], row2[1], zero, zero, row2[2]]
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*row1), -1),
                      jnp.stack(jnp.broadcast_arrays(*r2), -1)], -2)


def forward_dynamics(plant: Plant, q, dq, tau):
    """Joint accelerations ``q'' = H^-1 (tau - C q' - g)``, shape ``(..., 2)`` (rad/s²)."""
    th = _unstack(theta_from_plant(plant))
    ddq = forward_dynamics_terms(th, plant.l1, plant.gravity, trig(q[..., 0], q[..., 1]),
                                 (dq[..., 0], dq[..., 1]), (tau[..., 0], tau[..., 1]))
    return jnp.stack(jnp.broadcast_arrays(*ddq), -1)


__all__ = ["Plant", "theta_components", "theta_from_plant", "effective_link2", "inertia",
           "coriolis", "gravity", "regressor", "forward_dynamics", "forward_dynamics_terms",
           "friction", "friction_terms", "theta_after_step", "hcg"]
