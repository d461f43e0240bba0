"""The planar n-link arm's public vector functions (docs/model.md §14): arrays with trailing
axes ``(..., n)`` and any leading batch axes, built on the component forms of
:mod:`~jaxvs.model.planar.kinematics`, :mod:`~jaxvs.model.planar.dynamics` and
:mod:`~jaxvs.model.planar.camera`."""

from __future__ import annotations

import jax.numpy as jnp

from ..._speed import sincos
from ..camera import rotate_t
from ..robot import hcg as hcg  # noqa: F401 (the arm interface's, for any arm)
from .camera import image_jacobian_rate_terms, image_jacobian_terms, project_terms
from .dynamics import (coriolis_terms, dynamics_terms, forward_dynamics_terms, friction_terms,
                       gravity_terms, inertia_terms, kinetic_energy_terms,
                       potential_energy_terms, regressor_terms)
from .kinematics import arm_trig, camera_angle_terms, end_effector_terms, tip_jacobian_terms
from .params import PlanarArm, _parts, theta_components

def _setup(arm, q):
    th = theta_components(arm)
    l = _parts(arm.l)
    return th, l, arm_trig(_parts(q))


def _vec(parts):
    return jnp.stack(jnp.broadcast_arrays(*parts), -1)


def _mat(rows):
    return jnp.stack([_vec(r) for r in rows], -2)


def inertia(arm: PlanarArm, q):
    """Inertia matrix ``H(q)`` (eq. 2), shape ``(..., n, n)`` (kg m²)."""
    th, l, tr = _setup(arm, q)
    return _mat(inertia_terms(th, l, tr))


def coriolis(arm: PlanarArm, q, dq):
    """Coriolis/centripetal matrix ``C(q, q')`` in Christoffel form (``H' - 2C`` skew:
    Property 3.1, eq. 3), ``(..., n, n)`` (kg m²/s)."""
    th, l, tr = _setup(arm, q)
    return _mat(coriolis_terms(th, l, tr, _parts(dq)))


def gravity(arm: PlanarArm, q):
    """Gravity torques ``g(q)``, shape ``(..., n)`` (N m)."""
    th, l, tr = _setup(arm, q)
    return _vec(gravity_terms(th, l, arm.gravity, tr))


def inverse_dynamics(arm: PlanarArm, q, dq, ddq):
    """``H(q) q'' + C(q, q') q' + g(q)`` (eq. 2), shape ``(..., n)`` (N m)."""
    th, l, tr = _setup(arm, q)
    dq = _parts(dq)
    return _vec(dynamics_terms(th, l, arm.gravity, tr, dq, _parts(ddq), dq))


def regressor(arm: PlanarArm, q, dq, qa, qb):
    """Regressor ``Y(q, q', q_a, q_b)``, shape ``(..., n, 3n)``, ``Y theta = H q_a +
    C(q, q') q_b + g`` (Property 3.2, eq. 4); only the known ``l`` and gravity are used."""
    _, l, tr = _setup(arm, q)
    rows = regressor_terms(l, arm.gravity, tr, _parts(dq), _parts(qa), _parts(qb))
    ref = jnp.zeros(jnp.broadcast_shapes(*(jnp.shape(y) for r in rows for y in r
                                           if y is not None)))
    ref = ref.astype(jnp.result_type(*(y for r in rows for y in r if y is not None)))
    return _mat([[ref if y is None else y for y in r] for r in rows])


def forward_dynamics(arm: PlanarArm, q, dq, tau):
    """Joint accelerations ``q'' = H^-1 (tau - C q' - g)``, shape ``(..., n)`` (rad/s²)."""
    th, l, tr = _setup(arm, q)
    return _vec(forward_dynamics_terms(th, l, arm.gravity, tr, _parts(dq), _parts(tau)))


def friction(arm: PlanarArm, dq):
    """Joint friction torques of the true plant, ``(..., n)`` N m."""
    f = friction_terms(_parts(jnp.asarray(arm.friction_viscous)),
                       _parts(jnp.asarray(arm.friction_coulomb)), _parts(dq))
    return _vec(f)


def kinetic_energy(arm: PlanarArm, q, dq):
    """Kinetic energy ``½ q'^T H q'``, shape ``(...)`` (J)."""
    th, l, tr = _setup(arm, q)
    return kinetic_energy_terms(th, l, tr, _parts(dq))


def potential_energy(arm: PlanarArm, q):
    """Potential energy ``sum_i m_i g y_ci``, shape ``(...)`` (J; zero at joint 1's height)."""
    th, l, tr = _setup(arm, q)
    return potential_energy_terms(th, l, arm.gravity, tr)


def end_effector(arm: PlanarArm, q):
    """Tip (= camera) position ``p(q)``, shape ``(..., 2)`` (m)."""
    return _vec(end_effector_terms(_parts(arm.l), arm_trig(_parts(q))))


def tip_jacobian(arm: PlanarArm, q):
    """``dp/dq``, shape ``(..., 2, n)`` (m/rad)."""
    cols = tip_jacobian_terms(_parts(arm.l), arm_trig(_parts(q)))
    return _mat([[c[0] for c in cols], [c[1] for c in cols]])


def project(arm: PlanarArm, camera, q, s_o):
    """Image ``xi`` (px, ``(..., 2)``) of the object at ``s_o`` (m) seen from joints ``q``
    (eq. 5 with the camera on link n)."""
    tr = arm_trig(_parts(q))
    p = end_effector_terms(_parts(arm.l), tr)
    return _vec(project_terms(camera.kc, tr, p, _parts(s_o)))


def image_jacobian(arm: PlanarArm, camera, q, s_o):
    """``J = d xi / d q`` (px/rad), shape ``(..., 2, n)``."""
    tr = arm_trig(_parts(q))
    l = _parts(arm.l)
    xi = project_terms(camera.kc, tr, end_effector_terms(l, tr), _parts(s_o))
    return _mat(image_jacobian_terms(camera.kc, l, tr, xi))


def object_jacobian(camera, q):
    """``J_o = d xi / d s_o = k_c R(phi)^T`` (px/m), ``(..., 2, 2)``, ``phi = q1 + ... +
    qn``."""
    s, c = sincos(jnp.sum(jnp.asarray(q), -1))
    kc = camera.kc
    return _mat([[kc * c, kc * s], [-kc * s, kc * c]])


def object_jacobian_rate(camera, q, dq):
    """``J_o'`` along ``q'`` (px/m/s), ``(..., 2, 2)``: ``k_c phi' dR(phi)^T/dphi`` with
    ``phi' = q1' + ... + qn'``; ``J_o' v = phi' (J_o v)_perp``, ``(a, b)_perp = (b, -a)``."""
    s, c = sincos(jnp.sum(jnp.asarray(q), -1))
    w = camera.kc * jnp.sum(jnp.asarray(dq), -1)
    return _mat([[-w * s, w * c], [-w * c, -w * s]])


def image_jacobian_rate(arm: PlanarArm, camera, q, dq, s_o, v_o):
    """``J'``: total time derivative of ``J`` along ``(q', v_o)`` (px/s/rad), shape
    ``(..., 2, n)``."""
    tr = arm_trig(_parts(q))
    l = _parts(arm.l)
    kc = camera.kc
    xi = project_terms(kc, tr, end_effector_terms(l, tr), _parts(s_o))
    J = image_jacobian_terms(kc, l, tr, xi)
    dqp, v = _parts(dq), _parts(v_o)
    c, s = camera_angle_terms(tr)
    jov = rotate_t(c, s, kc * v[0], kc * v[1])
    dxi = tuple(sum(J[r][i] * dqp[i] for i in range(len(l))) + jov[r] for r in range(2))
    return _mat(image_jacobian_rate_terms(kc, l, tr, dqp, dxi))

