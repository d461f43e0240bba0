"""Adaptive impedance control law with visual feedback (paper eq. 12–17; docs/model.md §6).

    xi_r  = xi_d + xi_o,      e = xi_r - xi                                  (eq. 11)
    e'^   = xi_o' - J q' - J_o v_o^                                          (eq. 14)
    qr'   = J^-1 (xi_o' - J_o v_o^ + Lambda e)
    nu'   = qr' - q'                                                         (eq. 16)
    qr''  = J^-1 (xi_o'' - J_o' v_o^ - J_o dv_o^/dt + Lambda e'^ - J' qr')
    tau   = K nu' + Y(q, q', qr'', qr') theta^                               (eq. 15, 17)

``C^`` inside ``Y`` is evaluated at the measured ``q'`` and multiplied by ``qr'``.

The stages (``*_terms``) work on scalar components: a matrix gain is passed as the nested
tuple of its entries (``Lambda[i][j]``, see :func:`jaxvs._pytree.components`), a vector as a
pair. The public functions take arrays and wrap the same stages.
"""

from __future__ import annotations
from jax.typing import ArrayLike


import jax.numpy as jnp

from .._pytree import array_field, components, pytree_dataclass
from .planar import dynamics as planar_dynamics
from .camera import image_jacobian_rate_terms, image_jacobian_terms, rotate_t
from .dynamics import gravity_terms, inverse2, regressor_apply, regressor_terms
from .kinematics import Trig, trig


@pytree_dataclass
class Gains:
    """The filters' gains (paper Sec. 6), the harness's part of the loop: ``Mm``, ``Bb``,
    ``Kk`` (2,) the diagonals of the impedance matrices (0.01, 1, 30; eq. 10); ``b0`` 1/s²,
    ``b1`` 1/s the velocity filter (4e4, 400; eq. 13). The control law's gains (``Lambda``,
    ``K``, ``Gamma``, ``L``, ``theta_hat0``) are fields of the law, ``Scenario.controller``
    (:class:`jaxvs.AdaptiveLaw`)."""

    Mm: ArrayLike = array_field((0.01, 0.01))
    Bb: ArrayLike = array_field((1.0, 1.0))
    Kk: ArrayLike = array_field((30.0, 30.0))
    b0: ArrayLike = 4.0e4
    b1: ArrayLike = 400.0

    SHAPES = {"Mm": (2,), "Bb": (2,), "Kk": (2,)}
    RULES = {k: "positive" for k in ("Mm", "Bb", "Kk", "b0", "b1")}


# The law's gains that were fields of Gains before the controller interface (docs/changelog).
MOVED_GAINS = ("Lambda", "K", "Gamma", "L")


def _gains_init(init):
    def __init__(self, *args, **kwargs):
        moved = [k for k in kwargs if k in MOVED_GAINS]
        if moved:
            from ..errors import ScenarioError
            raise ScenarioError(
                f"Gains has no field {moved[0]}: the control law's gains are fields of the law, "
                f"Scenario.controller (the paper's: jaxvs.AdaptiveLaw({moved[0]}=...)); Gains "
                f"holds the filters' Mm, Bb, Kk, b0, b1")
        init(self, *args, **kwargs)
    __init__.__doc__ = init.__doc__
    return __init__


Gains.__init__ = _gains_init(Gains.__init__)

# The gains by their short names (study axes and the tuner): the paper's law's (shapes on the
# paper's arm) and the filters'.
GAIN_SHAPES = {"Lambda": (2, 2), "K": (2, 2), "Gamma": (7, 7), "L": (7, 7), "Mm": (2,),
               "Bb": (2,), "Kk": (2,), "b0": (), "b1": ()}


# --- stages of the closed loop (scalar form) --------------------------------------------------

def matvec2(A, x1, x2):
    """``A (x1, x2)`` for the nested 2-tuple ``A`` of a (2, 2) matrix's entries."""
    return A[0][0] * x1 + A[0][1] * x2, A[1][0] * x1 + A[1][1] * x2


def reference_terms(Lambda, kc, l1, l2, tr: Trig, dq, xi, e, dxo, ddxo, v, dv):
    """Reference joint rates ``qr'`` and ``qr''`` (eq. 14, 16, 17).

    ``Lambda``: nested tuple of entries (1/s); ``kc`` the controller's camera gain (px/m);
    ``tr`` the :class:`~jaxvs.model.kinematics.Trig` of ``q``; pairs: ``dq`` joint rates (rad/s),
    ``xi`` measured image (px), ``e`` image error (px), ``dxo``, ``ddxo`` impedance-filter
    rates (px/s, px/s²), ``v``, ``dv`` estimated object velocity and acceleration (m/s, m/s²).

    Returns ``(qr', qr'', det J)``.
    """
    c2, s2, s12, c12 = tr.c2, tr.s2, tr.s12, tr.c12
    dq1, dq2 = dq
    j11, j12, j21, j22 = image_jacobian_terms(kc, l1, l2, c2, s2, xi[0], xi[1])
    i11, i12, i21, i22, det = inverse2(j11, j12, j21, j22)
    jov1, jov2 = rotate_t(c12, s12, kc * v[0], kc * v[1])           # J_o v_o^
    jodv1, jodv2 = rotate_t(c12, s12, kc * dv[0], kc * dv[1])       # J_o dv_o^/dt
    jdq1, jdq2 = j11 * dq1 + j12 * dq2, j21 * dq1 + j22 * dq2        # J q'
    le1, le2 = matvec2(Lambda, e[0], e[1])
    a1, a2 = dxo[0] - jov1 + le1, dxo[1] - jov2 + le2
    dqr1, dqr2 = i11 * a1 + i12 * a2, i21 * a1 + i22 * a2           # qr'
    # J' along (q', v_o^): xi'^ = J q' + J_o v_o^;  J_o' v_o^ = phi' (J_o v_o^)_perp.
    dj11, dj12, dj21, dj22 = image_jacobian_rate_terms(kc, l1, c2, s2, dq2, jdq1 + jov1,
                                                       jdq2 + jov2)
    dphi = dq1 + dq2
    lde1, lde2 = matvec2(Lambda, dxo[0] - jdq1 - jov1, dxo[1] - jdq2 - jov2)
    b1 = ddxo[0] - dphi * jov2 - jodv1 + lde1 - (dj11 * dqr1 + dj12 * dqr2)
    b2 = ddxo[1] + dphi * jov1 - jodv2 + lde2 - (dj21 * dqr1 + dj22 * dqr2)
    ddqr1, ddqr2 = i11 * b1 + i12 * b2, i21 * b1 + i22 * b2         # qr''
    return (dqr1, dqr2), (ddqr1, ddqr2), det


def torque_terms(K, l1, gravity, tr: Trig, dq, dqr, ddqr, theta_hat):
    """Joint torque of eq. (15), ``tau = K nu' + Y(q, q', qr'', qr') theta^`` (N m).

    ``K``: nested tuple of entries; ``theta_hat``: 7 components. Returns ``(tau, nu,
    (row1, row2))`` with ``nu = nu' = qr' - q'`` (eq. 16, rad/s) and the sparse regressor rows
    of :func:`jaxvs.model.dynamics.regressor_terms` for the adaptation law.
    """
    dq1, dq2 = dq
    nu1, nu2 = dqr[0] - dq1, dqr[1] - dq2                            # nu' (eq. 16)
    rows = regressor_terms(l1, gravity, tr.s1, tr.c2, tr.s2, tr.s12, dq1, dq2, ddqr[0],
                           ddqr[1], dqr[0], dqr[1])
    y1, y2 = regressor_apply(*rows, theta_hat)
    k1, k2 = matvec2(K, nu1, nu2)
    return (k1 + y1, k2 + y2), (nu1, nu2), rows


def ibvs_torque_terms(K, l1, gravity, tr: Trig, dq, dqr, theta_hat):
    """Kinematic IBVS with a joint velocity loop (docs/model.md §12): ``tau = K (qr' - q') +
    g(q; theta^)``, no ``qr''`` feed-forward (``theta^`` stays ``theta^(0)``: no adaptation).
    Returns ``(tau, nu)``."""
    nu1, nu2 = dqr[0] - dq[0], dqr[1] - dq[1]
    g1, g2 = gravity_terms(theta_hat, l1, gravity, tr.s1, tr.s12)
    k1, k2 = matvec2(K, nu1, nu2)
    return (k1 + g1, k2 + g2), (nu1, nu2)


# --- the same law on a planar n-link arm (docs/model.md §14; component form) -----------------

def matvec(A, x):
    """``A x`` for the nested n-tuple ``A`` of an (n, n) matrix's entries and an n-tuple."""
    out = []
    for row in A:
        acc = row[0] * x[0]
        for a, b in zip(row[1:], x[1:]):
            acc = acc + a * b
        out.append(acc)
    return tuple(out)


def arm_torque_terms(K, l, gravity, tr, dq, dqr, ddqr, theta_hat):
    """Eq. (15) on a planar arm, ``tau = K nu' + Y(q, q', qr'', qr') theta^`` (n-tuple, N m):
    ``K`` nested n×n tuple, ``l`` n-tuple (m), ``tr`` the
    :class:`~jaxvs.model.planar.kinematics.ArmTrig` of ``q``, ``dq``, ``dqr``, ``ddqr`` n-tuples,
    ``theta_hat`` 3n components. Returns ``(tau, nu', rows)`` with the regressor rows of
    :func:`jaxvs.model.planar.dynamics.regressor_terms` for the adaptation law."""
    nu = tuple(a - b for a, b in zip(dqr, dq))                      # nu' (eq. 16)
    rows = planar_dynamics.regressor_terms(l, gravity, tr, dq, ddqr, dqr)
    y = planar_dynamics.regressor_apply(rows, theta_hat)
    return tuple(a + b for a, b in zip(matvec(K, nu), y)), nu, rows


def arm_ibvs_torque_terms(K, l, gravity, tr, dq, dqr, theta_hat):
    """IBVS on a planar arm (docs/model.md §12): ``tau = K (qr' - q') + g(q; theta^)`` with
    the arm's gravity model (:func:`jaxvs.model.planar.dynamics.gravity_terms`). Returns
    ``(tau, nu)``."""
    nu = tuple(a - b for a, b in zip(dqr, dq))
    g = planar_dynamics.gravity_terms(theta_hat, l, gravity, tr)
    return tuple(a + b for a, b in zip(matvec(K, nu), g)), nu


# --- public vector functions (trailing axes as documented, any leading batch axes) -----------

def _pair(v):
    return v[..., 0], v[..., 1]


def _stack(*parts):
    return jnp.stack(jnp.broadcast_arrays(*parts), -1)


def reference_rates(law, plant, camera, q, dq, xi, xi_o, dxi_o, ddxi_o, v_hat, dv_hat,
                    xi_d=(0.0, 0.0)):
    """``(qr', qr'')`` (rad/s, rad/s²; each ``(..., 2)``) of eq. (14)–(17) on the paper's
    two-link arm ``plant`` (its known ``l1``, ``l2``) for the gain ``law.Lambda`` (2, 2) 1/s
    (``law``: the paper's :class:`jaxvs.AdaptiveLaw`, :class:`jaxvs.IBVS`, or anything with a
    ``Lambda``), the measured image ``xi`` (px), the impedance output ``xi_o`` and its rates
    (px, px/s, px/s²), and the estimated object velocity ``v_hat`` and acceleration
    ``dv_hat`` (m/s, m/s²); ``camera`` is the controller's camera model. (A law of your own
    reads the same rates from its observation: :func:`jaxvs.reference_rates`.)"""
    xi_d = jnp.asarray(xi_d)
    e = xi_d + jnp.asarray(xi_o) - jnp.asarray(xi)
    dqr, ddqr, _ = reference_terms(components(jnp.asarray(law.Lambda), 2), camera.kc,
                                   plant.l1, plant.l2, trig(q[..., 0], q[..., 1]), _pair(dq),
                                   _pair(xi), _pair(e), _pair(dxi_o), _pair(ddxi_o),
                                   _pair(v_hat), _pair(dv_hat))
    return _stack(*dqr), _stack(*ddqr)


def torque(law, plant, q, dq, dqr, ddqr, theta_hat):
    """Joint torque ``K (qr' - q') + Y(q, q', qr'', qr') theta^`` (eq. 15), ``(..., 2)`` N m,
    of the paper's law with the gain ``law.K`` (2, 2) (``law``: a :class:`jaxvs.AdaptiveLaw`
    or anything with a ``K``); ``theta_hat`` (..., 7); only the known ``l1`` and gravity of
    the two-link ``plant`` are used."""
    th = tuple(theta_hat[..., i] for i in range(7))
    tau, _, _ = torque_terms(components(jnp.asarray(law.K), 2), plant.l1, plant.gravity,
                             trig(q[..., 0], q[..., 1]), _pair(dq), _pair(dqr), _pair(ddqr), th)
    return _stack(*tau)


def ibvs_torque(law, plant, q, dq, dqr, theta_hat):
    """IBVS torque ``K (qr' - q') + g(q; theta^)`` (docs/model.md §12), ``(..., 2)`` N m, with
    the gain ``law.K`` (2, 2) (``law``: a :class:`jaxvs.IBVS` or anything with a ``K``) on the
    paper's two-link ``plant``; ``theta_hat`` (..., 7)."""
    th = tuple(theta_hat[..., i] for i in range(7))
    tau, _ = ibvs_torque_terms(components(jnp.asarray(law.K), 2), plant.l1, plant.gravity,
                               trig(q[..., 0], q[..., 1]), _pair(dq), _pair(dqr), th)
    return _stack(*tau)
