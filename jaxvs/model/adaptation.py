"""Sigma-modification parameter update law (paper eq. 18; docs/model.md §7).

    theta^' = Gamma Y^T nu' - L theta^
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import components
from .planar.dynamics import regressor_transpose_apply as planar_transpose_apply
from .dynamics import regressor_terms, regressor_transpose_apply
from .kinematics import trig


def adaptation_terms(Gamma, L, rows, nu, theta_hat):
    """``theta^'`` (7 components) from the sparse regressor ``rows``
    (:func:`jaxvs.model.dynamics.regressor_terms`), the pair ``nu'`` (rad/s) and the 7 components of
    ``theta^``; ``Gamma`` and ``L`` are the nested 7-tuples of their entries (1/s)."""
    ytn = regressor_transpose_apply(*rows, nu[0], nu[1])
    return [sum(Gamma[i][j] * ytn[j] - L[i][j] * theta_hat[j] for j in range(7))
            for i in range(7)]


def adaptation_input_terms(Gamma, rows, nu):
    """``Gamma Y^T nu'`` (7 components), the part of eq. (18) driven by the tracking error
    (what a digital controller may hold over a tick, docs/model.md §11)."""
    ytn = regressor_transpose_apply(*rows, nu[0], nu[1])
    return [sum(Gamma[i][j] * ytn[j] for j in range(7)) for i in range(7)]


def leakage_terms(L, theta_hat):
    """``L theta^`` (7 components, or 3n for a planar arm), the sigma-modification's leakage
    of eq. (18)."""
    p = len(theta_hat)
    return [sum(L[i][j] * theta_hat[j] for j in range(p)) for i in range(p)]


def matrix_apply(A, x):
    """``A x`` for a matrix array ``A`` (..., p, p) and a p-tuple ``x`` of components, as a
    p-tuple: one batched matrix-vector product. On a planar arm (docs/model.md §14) ``Gamma``
    and ``L`` (3n × 3n) stay arrays: read each run's matrix contiguously, the three-link loop
    ran 2x faster than with the 162 entries as components (docs/model.md §14)."""
    v = jnp.stack(jnp.broadcast_arrays(*x), -1)
    out = jnp.einsum("...ij,...j->...i", A, v)
    return tuple(out[..., i] for i in range(out.shape[-1]))


def arm_adaptation_terms(Gamma, L, rows, nu, theta_hat):
    """Eq. (18) on a planar arm (docs/model.md §14): ``theta^'`` (3n components) from the
    regressor ``rows`` of :func:`jaxvs.model.planar.dynamics.regressor_terms`, the n-tuple
    ``nu'`` and the 3n components of ``theta^``; ``Gamma``, ``L`` arrays (..., 3n, 3n)
    (:func:`matrix_apply`)."""
    u = matrix_apply(Gamma, planar_transpose_apply(rows, nu))
    return [a - b for a, b in zip(u, matrix_apply(L, theta_hat))]


def arm_adaptation_input_terms(Gamma, rows, nu):
    """``Gamma Y^T nu'`` (3n components) on a planar arm (what a digital controller may hold
    over a tick, docs/model.md §11); ``Gamma`` an array (..., 3n, 3n)."""
    return list(matrix_apply(Gamma, planar_transpose_apply(rows, nu)))


def arm_leakage_terms(L, theta_hat):
    """``L theta^`` (3n components) on a planar arm; ``L`` an array (..., 3n, 3n)."""
    return list(matrix_apply(L, theta_hat))


def adaptation_rate(gains, plant, q, dq, dqr, ddqr, theta_hat):
    """``theta^' = Gamma Y(q, q', qr'', qr')^T (qr' - q') - L theta^`` (eq. 18), ``(..., 7)``,
    with ``q, q', qr', qr''`` ``(..., 2)`` and ``theta^`` ``(..., 7)``; ``gains`` the law
    holding ``Gamma`` and ``L`` (:class:`jaxvs.AdaptiveLaw`, e.g. ``Scenario.controller``)."""
    p = lambda v: (v[..., 0], v[..., 1])  # noqa: E731
    tr = trig(q[..., 0], q[..., 1])
    (dq1, dq2), (a1, a2), (b1, b2) = p(dq), p(ddqr), p(dqr)
    rows = regressor_terms(plant.l1, plant.gravity, tr.s1, tr.c2, tr.s2, tr.s12, dq1, dq2,
                           a1, a2, b1, b2)
    out = adaptation_terms(components(jnp.asarray(gains.Gamma), 2),
                           components(jnp.asarray(gains.L), 2), rows, (b1 - dq1, b2 - dq2),
                           tuple(theta_hat[..., i] for i in range(7)))
    return jnp.stack(jnp.broadcast_arrays(*out), -1)
