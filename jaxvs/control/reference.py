"""The paper's reference joint rates in array form, for laws written with ``jnp`` arrays
(docs/model.md §6, §10; :class:`jaxvs.Observation`).

    a    = xi_r' - J_o v^ + Lambda e                      (per point, Lambda 2 × 2)
    qr'  = J^+ a,            J^+ = (J^T J)^-1 J^T          (J^-1 when J is square)
    a'   = xi_r'' - J_o' v^ - J_o dv^/dt + Lambda e'^,    e'^ = xi_r' - J q' - J_o v^
    qr'' = (J^T J)^-1 (J'^T (a - J qr') + J^T (a' - J' qr'))

the exact time derivative of ``qr'`` along the estimated motion (for a square ``J`` it is
``J^-1 (a' - J' qr')``, eq. 17). The small systems are solved in closed form (the adjugate of
the square ``J``, or of ``J^T J`` for 2 or 3 joints): a batched ``jnp.linalg.solve`` of 2 × 2
systems made a law written with this function several times slower. The shipped laws use the
same equations in the loop's scalar form; ``tests/test_controllers.py`` checks that the two
agree.
"""

from __future__ import annotations

import jax.numpy as jnp

from .interface import Observation


def reference_rates(obs: Observation, Lambda):
    """``(qr', qr'')`` (n,) each (rad/s, rad/s²) of eq. (14)–(17) (the least-squares law of
    docs/model.md §10 with several points) for the gain ``Lambda`` (2, 2) 1/s acting on each
    point's error."""
    Lam = jnp.kron(jnp.eye(obs.m, dtype=obs.e.dtype), jnp.asarray(Lambda))
    J, Jo, dJ, dJo = obs.J, obs.J_o, obs.dJ, obs.dJ_o
    a = obs.dxi_r - Jo @ obs.v_hat + Lam @ obs.e
    da = obs.ddxi_r - dJo @ obs.v_hat - Jo @ obs.dv_hat + Lam @ obs.de_hat
    if J.shape[0] == J.shape[1]:  # the square law (eq. 16-17)
        Ji = _inverse(J)
        dqr = Ji @ a
        return dqr, Ji @ (da - dJ @ dqr)
    JtJi = _inverse(J.T @ J)
    dqr = JtJi @ (J.T @ a)
    return dqr, JtJi @ (dJ.T @ (a - J @ dqr) + J.T @ (da - dJ @ dqr))


def _inverse(A):
    """``A^-1`` of a 2 × 2 or 3 × 3 matrix by its adjugate (a larger one by
    ``jnp.linalg.inv``)."""
    n = A.shape[-1]
    if n == 2:
        (a, b), (c, d) = A
        return jnp.array([[d, -b], [-c, a]]) / (a * d - b * c)
    if n == 3:
        adj = jnp.stack([jnp.cross(A[1], A[2]), jnp.cross(A[2], A[0]),
                         jnp.cross(A[0], A[1])], -1)  # columns: cofactors of the rows
        return adj / jnp.dot(A[0], jnp.cross(A[1], A[2]))
    return jnp.linalg.inv(A)
