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

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import pytree_dataclass, static_field
from .camera import image_jacobian_terms, project_terms, reconstruct_terms, rotate, rotate_t
from .dynamics import inverse2


@pytree_dataclass
class Pattern:
    """Feature points: ``offsets`` (m, 2) m from the object point, ``xi_d`` (m, 2) px their
    desired images; ``m`` (static) the number of points."""

    offsets: object
    xi_d: object
    m: int = static_field(default=4)


def square_pattern(scenario, side=0.04) -> Pattern:
    """A square of 4 points, ``side`` m wide, centred on the object, with the desired images
    of the pattern seen with the camera centred on ``s_o`` at the initial ``phi``."""
    d = 0.5 * side * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    phi = float(np.sum(np.asarray(scenario.q0)))
    kc = float(np.asarray(scenario.camera_model.kc))
    c, s = np.cos(phi), np.sin(phi)
    xi_d = kc * np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    return Pattern(offsets=d, xi_d=xi_d, m=4)


# --- stages (scalar form: points as tuples of pairs) -----------------------------------------

def project_points(kc, tr, p, s_o, offsets):
    """Images of every point, a tuple of ``m`` pairs (px)."""
    return tuple(project_terms(kc, tr, p, (s_o[0] + d[0], s_o[1] + d[1])) for d in offsets)


def reconstruct_mean(kc, tr, p, xis, offsets):
    """Mean of the points' reconstructions minus the mean offset (the filter's input), m."""
    m = len(offsets)
    rec = [reconstruct_terms(kc, tr, p, xi) for xi in xis]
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


def rms_pair(es):
    """``(sqrt(mean_j e_jx²), sqrt(mean_j e_jy²))``: its squared norm is the mean squared
    error over the points."""
    m = len(es)
    return tuple(jnp.sqrt(sum(e[i] * e[i] for e in es) / m) for i in range(2))


def mean_pair(xs):
    """Mean of a tuple of pairs."""
    return tuple(sum(x[i] for x in xs) / len(xs) for i in range(2))


__all__ = ["Pattern", "square_pattern", "project_points", "reconstruct_mean",
           "reference_points_terms", "rms_pair", "mean_pair", "rotate"]
