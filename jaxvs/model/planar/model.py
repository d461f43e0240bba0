"""The planar n-link arm's model in the loop's component form (docs/model.md §14): the
stages of :mod:`~jaxvs.model.planar.kinematics`, :mod:`~jaxvs.model.planar.dynamics` and
:mod:`~jaxvs.model.planar.camera` behind the :class:`~jaxvs.model.robot.ArmModel`
interface."""

from __future__ import annotations
from jax import Array

import jax.numpy as jnp

from ..._pytree import components, pytree_dataclass
from ..._speed import materialize
from ..adaptation import arm_adaptation_input_terms, arm_adaptation_terms, arm_leakage_terms
from ..controller import arm_ibvs_torque_terms, arm_torque_terms
from ..features import _sym_det, arm_reference_terms
from ..robot import ArmModel, dense
from .camera import (image_jacobian_rate_terms, image_jacobian_terms, project_terms,
                     reconstruct_terms)
from .dynamics import (coriolis_terms, forward_dynamics_terms, friction_terms, gravity_terms,
                       inertia_terms, regressor_terms)
from .kinematics import arm_trig, camera_angle_terms, end_effector_terms


@pytree_dataclass
class PlanarModel(ArmModel):
    """A planar n-link arm (docs/model.md §14): ``l`` the n link lengths (a tuple, m),
    gravity ``g`` (m/s²) and ``det_scale`` the normalisation of the Jacobian measure
    (:func:`jaxvs.model.features.arm_det_scale`; ``None`` until the loop sets it)."""

    l: tuple
    g: Array
    det_scale: Array = None

    @property
    def n(self) -> int:
        return len(self.l)

    def trig(self, q):
        return arm_trig(q)

    def tip(self, tr):
        return end_effector_terms(self.l, tr)

    def camera_angle(self, tr):
        return camera_angle_terms(tr)

    def project(self, kc, tr, p, s):
        return project_terms(kc, tr, p, s)

    def reconstruct(self, kc, tr, p, xi):
        return reconstruct_terms(kc, tr, p, xi)

    def image_jacobian(self, kc, tr, xi):
        return image_jacobian_terms(kc, self.l, tr, xi)

    def image_jacobian_rate(self, kc, tr, dq, dxi):
        return image_jacobian_rate_terms(kc, self.l, tr, dq, dxi)

    def det_relative(self, det, kc):
        return det / self.det_scale

    def friction(self, Fv, Fc, dq):
        return friction_terms(Fv, Fc, dq)

    def jacobian_det(self, kc, tr, xis):
        """``det J`` (square: one point on two links) or ``sqrt(det J^T J)`` at the images
        ``xis`` (a tuple of pairs), as :meth:`reference` returns it."""
        Js = [self.image_jacobian(kc, tr, xi) for xi in xis]
        n = len(self.l)
        if 2 * len(Js) == n:
            (a, b), (c, d) = Js[0]
            return a * d - b * c
        A = [[sum(J[r][i] * J[r][k] for J in Js for r in range(2)) for k in range(n)]
             for i in range(n)]
        return jnp.sqrt(jnp.abs(_sym_det(A)))

    def forward_dynamics(self, th, tr, dq, tau):
        return forward_dynamics_terms(th, self.l, self.g, tr, dq, tau)

    def gravity(self, th, tr):
        return gravity_terms(th, self.l, self.g, tr)

    def inertia(self, th, tr):
        return inertia_terms(th, self.l, tr)

    def coriolis(self, th, tr, dq):
        return coriolis_terms(th, self.l, tr, dq)

    def regressor(self, tr, dq, qa, qb):
        rows = regressor_terms(self.l, self.g, tr, dq, qa, qb)
        return dense(rows, dq[0])

    def reference(self, Lambda, kc, tr, q, dq, xi, e, dxo, ddxo, v, dv, pattern: bool):
        xis, es = (xi, e) if pattern else ((xi,), (e,))
        dqr, ddqr, det = arm_reference_terms(Lambda, kc, self.l, tr, dq, xis, es, dxo, ddxo,
                                             v, dv)
        if 2 * len(xis) != len(self.l):  # least squares: det(J^T J) -> sqrt, as the pattern
            det = jnp.sqrt(jnp.abs(det))
        return materialize((dqr, ddqr, det))

    def adaptive_torque(self, K, tr, dq, dqr, ddqr, th):
        return materialize(arm_torque_terms(K, self.l, self.g, tr, dq, dqr,
                                            ddqr, th))

    def adaptation(self, Gamma, L, rows, nu, th):
        return arm_adaptation_terms(Gamma, L, rows, nu, th)

    def adaptation_input(self, Gamma, rows, nu):
        return arm_adaptation_input_terms(Gamma, rows, nu)

    def leakage(self, L, th):
        return arm_leakage_terms(L, th)

    def ibvs_torque(self, K, tr, dq, dqr, th):
        return arm_ibvs_torque_terms(K, self.l, self.g, tr, dq, dqr, th)

    def gain_form(self, name, value):
        if name in ("Gamma", "L"):  # 3n × 3n: one matrix-vector product each (matrix_apply)
            return jnp.asarray(value)
        return components(jnp.asarray(value), 2)
