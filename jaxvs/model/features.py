"""More feature points than joints (paper Remark 1; docs/model.md §10, the [chosen] form).

The object carries ``m`` points at fixed offsets ``d_j`` (m, in the object plane; the pattern
translates with ``s_o(t)`` and does not rotate). Point ``j`` images at

    xi_j = k_c R(phi)^T (s_o + d_j - p(q))

its rows of the stacked ``J`` (2m × 2) are the square-case ``J`` at ``xi_j``, and ``J_o`` is
``k_c R(phi)^T`` for every point. With ``e_j = xi_d,j + xi_o - xi_j`` the law is the
least-squares one,

    qr'  = J^+ (xi_o' - J_o v_o^ + Lambda e_j)_j,      J^+ = (J^T J)^-1 J^T
    qr'' = d/dt qr'  along (q', v_o^, dv_o^/dt), with e'^_j = xi_o' - J_j q' - J_o v_o^

(``Lambda`` acts on each point), which is the paper's square law when ``m = 1``. The velocity
filter is fed the mean of the points' reconstructions minus the mean offset; the error
metrics are RMS over the points.
"""

from __future__ import annotations
from jax.typing import ArrayLike

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import pytree_dataclass, static_field
from .planar import camera as planar_camera
from .planar.dynamics import solve_spd_terms
from .planar.kinematics import camera_angle_terms, cumulative
from .camera import image_jacobian_terms, project_terms, reconstruct_terms, rotate, rotate_t
from .controller import matvec2
from .dynamics import inverse2


@pytree_dataclass
class Pattern:
    """Feature points: ``offsets`` (m, 2) m from the object point, ``xi_d`` (m, 2) px their
    desired images; ``m`` (static) the number of points."""

    offsets: ArrayLike
    xi_d: ArrayLike
    m: int = static_field(default=4)

    SHAPES = {"offsets": ("m", 2), "xi_d": ("m", 2)}


def square_pattern(scenario, side=0.04) -> Pattern:
    """A square of 4 points, ``side`` m wide, centred on the object, with the desired images
    of the pattern seen with the camera centred on ``s_o`` at the initial ``phi``."""
    d = 0.5 * side * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    phi = float(np.sum(np.asarray(scenario.q0)))
    kc = float(np.asarray(scenario.camera_model.kc))
    c, s = np.cos(phi), np.sin(phi)
    xi_d = kc * np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    return Pattern(offsets=d, xi_d=xi_d, m=4)


def centred_pattern(scenario, offsets) -> Pattern:
    """The points at ``offsets`` (m, 2) m from the object with §10's default desired images:
    the pattern seen with the camera centred on ``s_o`` at the initial camera angle
    ``phi = q1 + ... + qn`` (any arm), ``xi_d,j = k_c^ R(phi)^T d_j``."""
    d = np.array(offsets, dtype=np.float64).reshape(-1, 2)
    phi = float(np.sum(np.asarray(scenario.q0)))
    kc = float(np.asarray(scenario.camera_model.kc))
    c, s = np.cos(phi), np.sin(phi)
    xi_d = kc * np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    return Pattern(offsets=d, xi_d=xi_d, m=int(d.shape[0]))


# --- stages (scalar form: points as tuples of pairs) -----------------------------------------

def project_points(kc, tr, p, s_o, offsets, project=project_terms):
    """Images of every point, a tuple of ``m`` pairs (px); ``project`` is the plant kind's
    projection (:func:`jaxvs.model.planar.camera.project_terms` for a planar arm's ``ArmTrig``)."""
    return tuple(project(kc, tr, p, (s_o[0] + d[0], s_o[1] + d[1])) for d in offsets)


def reconstruct_mean(kc, tr, p, xis, offsets, reconstruct=reconstruct_terms):
    """Mean of the points' reconstructions minus the mean offset (the filter's input), m;
    ``reconstruct`` as ``project`` in :func:`project_points`."""
    m = len(offsets)
    rec = [reconstruct(kc, tr, p, xi) for xi in xis]
    return tuple(sum(r[i] for r in rec) / m - sum(d[i] for d in offsets) / m for i in range(2))


def _qr_dot(Lambda, kc, l1, l2, c2, s2, c12, s12, xis, e, dxo, v):
    """``qr' = J^+ (xi_o' - J_o v + Lambda e_j)_j`` from scalar inputs."""
    jov = rotate_t(c12, s12, kc * v[0], kc * v[1])
    jtj = [[0.0, 0.0], [0.0, 0.0]]
    jta = [0.0, 0.0]
    for xi, ej in zip(xis, e):
        j11, j12, j21, j22 = image_jacobian_terms(kc, l1, l2, c2, s2, xi[0], xi[1])
        a1 = dxo[0] - jov[0] + Lambda[0][0] * ej[0] + Lambda[0][1] * ej[1]
        a2 = dxo[1] - jov[1] + Lambda[1][0] * ej[0] + Lambda[1][1] * ej[1]
        jtj = [[jtj[0][0] + j11 * j11 + j21 * j21, jtj[0][1] + j11 * j12 + j21 * j22],
               [jtj[1][0] + j12 * j11 + j22 * j21, jtj[1][1] + j12 * j12 + j22 * j22]]
        jta = [jta[0] + j11 * a1 + j21 * a2, jta[1] + j12 * a1 + j22 * a2]
    i11, i12, i21, i22, det = inverse2(jtj[0][0], jtj[0][1], jtj[1][0], jtj[1][1])
    return (i11 * jta[0] + i12 * jta[1], i21 * jta[0] + i22 * jta[1]), det


def reference_points_terms(Lambda, kc, l1, l2, q, dq, xis, e, dxo, ddxo, v, dv):
    """``(qr', qr'', det(J^T J))`` of the least-squares law for ``m`` points (``q``, ``dq``
    pairs; ``xis``, ``e`` tuples of pairs). ``qr''`` is the exact time derivative of ``qr'``
    along ``(q', v_o^, dv_o^/dt, xi_o'')`` with ``xi_j'`` estimated as ``J_j q' + J_o v_o^``
    and ``e'^_j`` for ``e_j'`` (a ``jax.jvp``)."""

    def f(q1, q2, xis, e, dxo, v):
        tr = (jnp.cos(q2), jnp.sin(q2), jnp.cos(q1 + q2), jnp.sin(q1 + q2))
        return _qr_dot(Lambda, kc, l1, l2, *tr, xis, e, dxo, v)[0]

    c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
    c12, s12 = jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])
    jov = rotate_t(c12, s12, kc * v[0], kc * v[1])
    dxis, de = [], []
    for xi in xis:
        j11, j12, j21, j22 = image_jacobian_terms(kc, l1, l2, c2, s2, xi[0], xi[1])
        dxi = (j11 * dq[0] + j12 * dq[1] + jov[0], j21 * dq[0] + j22 * dq[1] + jov[1])
        dxis.append(dxi)
        de.append((dxo[0] - dxi[0], dxo[1] - dxi[1]))   # e'^_j = xi_o' - J_j q' - J_o v^
    primals = (q[0], q[1], tuple(xis), tuple(e), tuple(dxo), tuple(v))
    tangents = (dq[0], dq[1], tuple(dxis), tuple(de), tuple(ddxo), tuple(dv))
    dqr, ddqr = jax.jvp(f, primals, tangents)
    _, det = _qr_dot(Lambda, kc, l1, l2, c2, s2, c12, s12, xis, e, dxo, v)
    return dqr, ddqr, det


# --- the law on a planar n-link arm (docs/model.md §14) ---------------------------------------

def _dot(row, x):
    """``sum_i row[i] x[i]`` of two equally long tuples."""
    out = row[0] * x[0]
    for a, b in zip(row[1:], x[1:]):
        out = out + a * b
    return out


def _sym_det(A):
    """Determinant of a symmetric 2×2 or 3×3 nested tuple (entries ``i >= j`` read)."""
    if len(A) == 2:
        return A[0][0] * A[1][1] - A[1][0] * A[1][0]
    a, b, c = A[0][0], A[1][0], A[2][0]
    d, e, f = A[1][1], A[2][1], A[2][2]
    return a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)


def arm_reference_terms(Lambda, kc, l, tr, dq, xis, e, dxo, ddxo, v, dv):
    """``(qr', qr'', det)`` of the law of docs/model.md §10 on a planar n-link arm (§14),
    the camera on link n.

    ``Lambda`` nested 2×2 tuple (1/s), acting on each point's error; ``kc`` the controller's
    camera gain (px/m); ``l`` n-tuple (m); ``tr`` the
    :class:`~jaxvs.model.planar.kinematics.ArmTrig` of ``q``; ``dq`` n-tuple (rad/s); ``xis``,
    ``e`` tuples of ``m`` pairs, the measured images and the errors ``e_j = xi_d,j + xi_o -
    xi_j`` (px); ``dxo``, ``ddxo`` the impedance filter's rates (px/s, px/s²), ``v``, ``dv``
    the estimated object velocity and acceleration (m/s, m/s²), pairs.

    With ``J_j`` point ``j``'s rows of the stacked ``J`` (2m × n,
    :func:`~jaxvs.model.planar.camera.image_jacobian_terms` at ``xi_j``), ``a_j = xi_o' - J_o v^ +
    Lambda e_j`` and its rate along ``(q', v^, dv^/dt, xi_o'')`` with ``xi_j'`` estimated as
    ``J_j q' + J_o v^`` (eq. 7),
    ``a_j' = xi_o'' - J_o' v^ - J_o dv^/dt + Lambda e'^_j``, ``e'^_j = xi_o' - J_j q' - J_o v^``:

    - square (``2m = n``: one point, two links): ``qr' = J^-1 a``, ``qr'' = J^-1 (a' - J' qr')``
      (eq. 16–17), ``det = det J``;
    - otherwise the least-squares law ``J^T J qr' = J^T a`` and its exact time derivative,
      ``J^T J qr'' = J'^T (a - J qr') + J^T (a' - J' qr')`` (the same ``J^T J``, solved by
      :func:`~jaxvs.model.planar.dynamics.solve_spd_terms`), ``det = det(J^T J)``.

    Both equal the ``jax.jvp`` of ``qr'`` along those rates (``tests/test_nlink.py``).
    """
    n, m = len(l), len(xis)
    c, s = camera_angle_terms(tr)
    jov = rotate_t(c, s, kc * v[0], kc * v[1])            # J_o v^
    jodv = rotate_t(c, s, kc * dv[0], kc * dv[1])         # J_o dv^/dt
    dphi = cumulative(dq)[-1]                         # phi' = q1' + ... + qn'
    Js, dJs, a, ad = [], [], [], []
    for xi, ej in zip(xis, e):
        J = planar_camera.image_jacobian_terms(kc, l, tr, xi)
        dxi = (_dot(J[0], dq) + jov[0], _dot(J[1], dq) + jov[1])    # xi_j'^ = J_j q' + J_o v^
        le = matvec2(Lambda, ej[0], ej[1])
        lde = matvec2(Lambda, dxo[0] - dxi[0], dxo[1] - dxi[1])      # Lambda e'^_j
        a.append((dxo[0] - jov[0] + le[0], dxo[1] - jov[1] + le[1]))
        # J_o' v^ = phi' (J_o v^)_perp, (a, b)_perp = (b, -a)
        ad.append((ddxo[0] - dphi * jov[1] - jodv[0] + lde[0],
                   ddxo[1] + dphi * jov[0] - jodv[1] + lde[1]))
        Js.append(J)
        dJs.append(planar_camera.image_jacobian_rate_terms(kc, l, tr, dq, dxi))
    if 2 * m == n:                                        # the square law (eq. 16-17)
        (j11, j12), (j21, j22) = Js[0]
        i11, i12, i21, i22, det = inverse2(j11, j12, j21, j22)
        (a1, a2), (b1, b2), dJ = a[0], ad[0], dJs[0]
        dqr = (i11 * a1 + i12 * a2, i21 * a1 + i22 * a2)
        b1, b2 = b1 - _dot(dJ[0], dqr), b2 - _dot(dJ[1], dqr)
        return dqr, (i11 * b1 + i12 * b2, i21 * b1 + i22 * b2), det
    col = lambda M, j: (M[0][j], M[1][j])                  # noqa: E731 (column j of a 2×n)
    A = [[None] * n for _ in range(n)]
    for i in range(n):
        for k in range(i + 1):
            A[i][k] = A[k][i] = _sum(_dot(col(J, i), col(J, k)) for J in Js)   # J^T J
    b = tuple(_sum(_dot(col(J, i), aj) for J, aj in zip(Js, a)) for i in range(n))  # J^T a
    dqr = solve_spd_terms(A, b)
    b2 = []
    for i in range(n):
        terms = []
        for J, dJ, aj, adj in zip(Js, dJs, a, ad):
            res = (aj[0] - _dot(J[0], dqr), aj[1] - _dot(J[1], dqr))     # a_j - J_j qr'
            g = (adj[0] - _dot(dJ[0], dqr), adj[1] - _dot(dJ[1], dqr))   # a_j' - J_j' qr'
            terms.append(_dot(col(dJ, i), res) + _dot(col(J, i), g))
        b2.append(_sum(terms))
    return dqr, solve_spd_terms(A, tuple(b2)), _sym_det(A)


def _sum(xs):
    """Sum of a non-empty sequence of arrays (no leading zero)."""
    xs = list(xs)
    out = xs[0]
    for x in xs[1:]:
        out = out + x
    return out


def arm_det_scale(kc, l, offsets):
    """The normalisation of the arm's Jacobian measure (docs/model.md §14): ``det_rel =
    det / det_scale`` with ``det`` of :func:`arm_reference_terms`. Two links: ``m k_c² l1 l2``
    (``|det J| / (k_c² l1 l2)`` for one point, §3; ``sqrt(det J^T J) / (m k_c² l1 l2)`` for
    ``m`` points, as the pattern path). Three links: ``sqrt(det J^T J) = |l1 l2 sin q2| m k_c³
    S`` with ``S² = sum_j |d_j - mean d|²`` (the pose Jacobian's determinant ``l1 l2 sin q2``
    times that of the image map of ``m`` points), so the scale is ``m k_c³ l1 l2 S`` and
    ``det_rel = |sin q2|`` with an exact camera. ``offsets``: tuple of ``m`` pairs (m)."""
    m = max(len(offsets), 1)
    if len(l) == 2:
        return m * kc ** 2 * l[0] * l[1]
    mx = _sum(d[0] for d in offsets) / m
    my = _sum(d[1] for d in offsets) / m
    spread = jnp.sqrt(_sum((d[0] - mx) ** 2 + (d[1] - my) ** 2 for d in offsets))
    return m * kc ** 3 * l[0] * l[1] * spread


def rms_pair(es):
    """``(sqrt(mean_j e_jx²), sqrt(mean_j e_jy²))``: its squared norm is the mean squared
    error over the points."""
    m = len(es)
    return tuple(jnp.sqrt(sum(e[i] * e[i] for e in es) / m) for i in range(2))


def mean_pair(xs):
    """Mean of a tuple of pairs."""
    return tuple(sum(x[i] for x in xs) / len(xs) for i in range(2))


__all__ = ["Pattern", "square_pattern", "centred_pattern", "project_points",
           "reconstruct_mean", "reference_points_terms", "arm_reference_terms", "arm_det_scale",
           "rms_pair", "mean_pair", "rotate"]
