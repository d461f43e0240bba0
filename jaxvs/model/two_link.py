"""The paper's two-link arm's model in the loop's component form (docs/model.md §1–§3, §6–§7):
the closed forms of :mod:`jaxvs.model.dynamics`, :mod:`jaxvs.model.camera`,
:mod:`jaxvs.model.controller` and :mod:`jaxvs.model.adaptation` behind the
:class:`~jaxvs.model.robot.ArmModel` interface."""

from __future__ import annotations
from jax import Array

import jax.numpy as jnp

from .._pytree import components, pytree_dataclass
from .._speed import materialize
from . import dynamics as _dyn
from .adaptation import adaptation_input_terms, adaptation_terms, leakage_terms
from .camera import (image_jacobian_rate_terms, image_jacobian_terms, project_terms,
                     reconstruct_terms)
from .controller import ibvs_torque_terms, reference_terms, torque_terms
from .features import reference_points_terms
from .kinematics import end_effector_terms, trig
from .robot import ArmModel


@pytree_dataclass
class TwoLinkModel(ArmModel):
    """The paper's two-link arm (docs/model.md §1–§3), closed forms: ``l1``, ``l2`` (m),
    gravity ``g`` (m/s²)."""

    l1: Array
    l2: Array
    g: Array

    @property
    def n(self) -> int:
        return 2

    def trig(self, q):
        return trig(*q)

    def tip(self, tr):
        return end_effector_terms(self.l1, self.l2, tr)

    def camera_angle(self, tr):
        return tr.c12, tr.s12

    def project(self, kc, tr, p, s):
        return project_terms(kc, tr, p, s)

    def reconstruct(self, kc, tr, p, xi):
        return reconstruct_terms(kc, tr, p, xi)

    def image_jacobian(self, kc, tr, xi):
        j11, j12, j21, j22 = image_jacobian_terms(kc, self.l1, self.l2, tr.c2, tr.s2, xi[0],
                                                  xi[1])
        return (j11, j12), (j21, j22)

    def image_jacobian_rate(self, kc, tr, dq, dxi):
        a, b, c, d = image_jacobian_rate_terms(kc, self.l1, tr.c2, tr.s2, dq[1], dxi[0],
                                               dxi[1])
        return (a, b), (c, d)

    def det_relative(self, det, kc):
        return det / (kc ** 2 * self.l1 * self.l2)

    def jacobian_det(self, kc, tr, xis):
        """``det J`` (one point) or ``sqrt(det J^T J) / m`` (``m`` points) at the images
        ``xis`` (a tuple of pairs), as :meth:`reference` returns it."""
        Js = [self.image_jacobian(kc, tr, xi) for xi in xis]
        if len(Js) == 1:
            (a, b), (c, d) = Js[0]
            return a * d - b * c
        a = sum(J[0][0] * J[0][0] + J[1][0] * J[1][0] for J in Js)
        b = sum(J[0][0] * J[0][1] + J[1][0] * J[1][1] for J in Js)
        d = sum(J[0][1] * J[0][1] + J[1][1] * J[1][1] for J in Js)
        return jnp.sqrt(jnp.abs(a * d - b * b)) / len(Js)

    def forward_dynamics(self, th, tr, dq, tau):
        return _dyn.forward_dynamics_terms(th, self.l1, self.g, tr, dq, tau)

    def friction(self, Fv, Fc, dq):
        return _dyn.friction_terms(Fv, Fc, dq)

    def gravity(self, th, tr):
        return _dyn.gravity_terms(th, self.l1, self.g, tr.s1, tr.s12)

    def inertia(self, th, tr):
        h11, h12, h22 = _dyn.inertia_terms(th, self.l1, tr.c2)
        return (h11, h12), (h12, h22)

    def coriolis(self, th, tr, dq):
        h = _dyn.coriolis_h(th, self.l1, tr.s2)
        return (-h * dq[1], -h * (dq[0] + dq[1])), (h * dq[0], 0.0 * h)

    def regressor(self, tr, dq, qa, qb):
        row1, row2 = _dyn.regressor_terms(self.l1, self.g, tr.s1, tr.c2, tr.s2, tr.s12,
                                          dq[0], dq[1], qa[0], qa[1], qb[0], qb[1])
        zero = jnp.zeros_like(row1[0])
        return tuple(row1), (zero, zero, row2[0], row2[1], zero, zero, row2[2])

    def reference(self, Lambda, kc, tr, q, dq, xi, e, dxo, ddxo, v, dv, pattern: bool):
        if pattern:  # m feature points: the least-squares law (§10)
            dqr, ddqr, det = reference_points_terms(Lambda, kc, self.l1, self.l2, q, dq, xi,
                                                    e, dxo, ddxo, v, dv)
            return dqr, ddqr, jnp.sqrt(jnp.abs(det)) / len(xi)  # |det J| when m = 1
        return materialize(reference_terms(Lambda, kc, self.l1, self.l2, tr, dq, xi, e, dxo,
                                           ddxo, v, dv))

    def adaptive_torque(self, K, tr, dq, dqr, ddqr, th):
        """``tau = K nu' + Y theta^`` (eq. 15) and the regressor rows: ``(tau, nu', rows)``."""
        return materialize(torque_terms(K, self.l1, self.g, tr, dq, dqr, ddqr, th))

    def adaptation(self, Gamma, L, rows, nu, th):
        """``theta^' = Gamma Y^T nu' - L theta^`` (eq. 18)."""
        return adaptation_terms(Gamma, L, rows, nu, th)

    def adaptation_input(self, Gamma, rows, nu):
        """``Gamma Y^T nu'`` (what a digital controller may hold over a tick, §11)."""
        return adaptation_input_terms(Gamma, rows, nu)

    def leakage(self, L, th):
        """``L theta^``, the sigma-modification's leakage."""
        return leakage_terms(L, th)

    def ibvs_torque(self, K, tr, dq, dqr, th):
        """IBVS ``tau = K (qr' - q') + g(q; theta^)`` (§12): ``(tau, nu')``."""
        return ibvs_torque_terms(K, self.l1, self.g, tr, dq, dqr, th)

    def gain_form(self, name, value):
        return components(jnp.asarray(value), 2)


