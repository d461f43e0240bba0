"""Adaptive impedance control law with visual feedback (paper eq. 12–17; SPEC §6).

    xi_r  = xi_d + xi_o,      e = xi_r - xi                                  (eq. 11)
    e'^   = xi_o' - J q' - J_o v_o^                                          (eq. 14)
    qr'   = J^-1 (xi_o' - J_o v_o^ + Lambda e)
    nu'   = qr' - q'                                                         (eq. 16)
    qr''  = J^-1 (xi_o'' - J_o' v_o^ - J_o dv_o^/dt + Lambda e'^ - J' qr')
    tau   = K nu' + Y(q, q', qr'', qr') theta^                               (eq. 15, 17)

``C^`` inside ``Y`` is evaluated at the measured ``q'`` and multiplied by ``qr'``.
"""

from __future__ import annotations

import numpy as np

from ._pytree import array_field, pytree_dataclass
from .camera import image_jacobian_rate_terms, image_jacobian_terms, rotate_t
from .dynamics import inverse2, regressor_apply, regressor_terms


@pytree_dataclass
class Gains:
    """Controller, impedance and filter gains (paper Sec. 6).

    ``Lambda`` (2, 2) 1/s and ``K`` (2, 2) N m s/rad: positive definite (paper: ``15 I``,
    ``100 I``). ``Gamma`` (7, 7) and ``L`` (7, 7) 1/s: positive definite adaptation gains
    (``0.9 I``, ``0.00025 I``). ``Mm``, ``Bb``, ``Kk`` (2,): diagonals of the impedance
    matrices (0.01, 1, 30). ``b0`` 1/s², ``b1`` 1/s: velocity filter (4e4, 400).
    """

    Lambda: object = array_field(15.0 * np.eye(2))
    K: object = array_field(100.0 * np.eye(2))
    Gamma: object = array_field(0.9 * np.eye(7))
    L: object = array_field(0.00025 * np.eye(7))
    Mm: object = array_field((0.01, 0.01))
    Bb: object = array_field((1.0, 1.0))
    Kk: object = array_field((30.0, 30.0))
    b0: object = 4.0e4
    b1: object = 400.0


def matvec2(A, x1, x2):
    """``A (x1, x2)`` for a (2, 2) array ``A`` or a nested 2-tuple of its entries."""
    return A[0][0] * x1 + A[0][1] * x2, A[1][0] * x1 + A[1][1] * x2


def reference_terms(gains: Gains, kc, l1, l2, trig, dq, xi, e, dxo, ddxo, v, dv):
    """Reference joint rates ``qr'`` and ``qr''`` (eq. 14, 16, 17) from scalar components.

    ``trig = (s1, c2, s2, s12, c12)``; ``kc`` the controller's camera gain (px/m); ``dq``
    joint rates; ``xi`` measured image (px); ``e`` image error (px); ``dxo``, ``ddxo``
    impedance-filter rates (px/s, px/s²); ``v``, ``dv`` estimated object velocity and
    acceleration (m/s, m/s²). Each argument pair is a 2-tuple.

    Returns ``(qr', qr'', detJ)``.
    """
    _, c2, s2, s12, c12 = trig
    dq1, dq2 = dq
    j11, j12, j21, j22 = image_jacobian_terms(kc, l1, l2, c2, s2, xi[0], xi[1])
    i11, i12, i21, i22, det = inverse2(j11, j12, j21, j22)
    jov1, jov2 = rotate_t(c12, s12, kc * v[0], kc * v[1])           # J_o v_o^
    jodv1, jodv2 = rotate_t(c12, s12, kc * dv[0], kc * dv[1])       # J_o dv_o^/dt
    jdq1, jdq2 = j11 * dq1 + j12 * dq2, j21 * dq1 + j22 * dq2        # J q'
    le1, le2 = matvec2(gains.Lambda, e[0], e[1])
    a1, a2 = dxo[0] - jov1 + le1, dxo[1] - jov2 + le2
    dqr1, dqr2 = i11 * a1 + i12 * a2, i21 * a1 + i22 * a2           # qr'
    # J' along (q', v_o^): xi'^ = J q' + J_o v_o^;  J_o' v_o^ = phi' (J_o v_o^)_perp.
    dj11, dj12, dj21, dj22 = image_jacobian_rate_terms(kc, l1, c2, s2, dq2, jdq1 + jov1,
                                                       jdq2 + jov2)
    dphi = dq1 + dq2
    lde1, lde2 = matvec2(gains.Lambda, dxo[0] - jdq1 - jov1, dxo[1] - jdq2 - jov2)
    b1 = ddxo[0] - dphi * jov2 - jodv1 + lde1 - (dj11 * dqr1 + dj12 * dqr2)
    b2 = ddxo[1] + dphi * jov1 - jodv2 + lde2 - (dj21 * dqr1 + dj22 * dqr2)
    ddqr1, ddqr2 = i11 * b1 + i12 * b2, i21 * b1 + i22 * b2         # qr''
    return (dqr1, dqr2), (ddqr1, ddqr2), det


def torque_terms(gains: Gains, l1, gravity, trig, dq, dqr, ddqr, theta_hat):
    """Joint torque of eq. (15), ``tau = K nu' + Y(q, q', qr'', qr') theta^``.

    Returns ``(tau, nu, (row1, row2))`` with ``nu = nu' = qr' - q'`` (eq. 16, rad/s) and the
    sparse regressor rows of :func:`jaxvs.dynamics.regressor_terms` for the adaptation law.
    """
    s1, c2, s2, s12, _ = trig
    dq1, dq2 = dq
    nu1, nu2 = dqr[0] - dq1, dqr[1] - dq2                            # nu' (eq. 16)
    rows = regressor_terms(l1, gravity, s1, c2, s2, s12, dq1, dq2, ddqr[0], ddqr[1], dqr[0],
                           dqr[1])
    y1, y2 = regressor_apply(*rows, theta_hat)
    k1, k2 = matvec2(gains.K, nu1, nu2)
    return (k1 + y1, k2 + y2), (nu1, nu2), rows


def control_terms(gains: Gains, kc, l1, l2, gravity, trig, dq, xi, e, dxo, ddxo, v, dv,
                  theta_hat):
    """Joint torque of eq. (15) from scalar components: :func:`reference_terms` then
    :func:`torque_terms`. Returns ``(tau, nu, (row1, row2), detJ)``."""
    dqr, ddqr, det = reference_terms(gains, kc, l1, l2, trig, dq, xi, e, dxo, ddxo, v, dv)
    tau, nu, rows = torque_terms(gains, l1, gravity, trig, dq, dqr, ddqr, theta_hat)
    return tau, nu, rows, det
