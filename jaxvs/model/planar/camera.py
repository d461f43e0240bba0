"""The camera on link n of a planar arm in component form (docs/model.md §3, §14): projection,
reconstruction and the image Jacobian ``d xi / d q`` with its time derivative."""

from __future__ import annotations

from ..camera import rotate, rotate_t
from .kinematics import ArmTrig, camera_angle_terms, cumulative, relative

def project_terms(kc, tr: ArmTrig, p, s_o):
    """Image ``xi = k_c R(phi)^T (s_o - p)`` (eq. 5, pair, px) of the object at ``s_o``
    seen from the tip ``p`` (pairs, m), camera angle ``phi = phi_n``."""
    c, s = camera_angle_terms(tr)
    return rotate_t(c, s, kc * (s_o[0] - p[0]), kc * (s_o[1] - p[1]))


def reconstruct_terms(kc, tr: ArmTrig, p, xi):
    """Object position ``p + R(phi) xi / k_c`` (pair, m) from an image point."""
    c, s = camera_angle_terms(tr)
    rx, ry = rotate(c, s, xi[0] / kc, xi[1] / kc)
    return p[0] + rx, p[1] + ry


def _camera_frame(l, tr):
    """``(cos, sin)(phi_k - phi_n)`` for k < n (the camera-frame direction of ``w_k``)."""
    n = len(l)
    return [relative(tr, k, n - 1) for k in range(n - 1)]


def image_jacobian_terms(kc, l, tr: ArmTrig, xi):
    """``J = d xi / d q`` (px/rad) at image point ``xi`` (pair, px): nested ``J[row][col]``,
    2 rows of n. Column ``i`` is ``(xi2, -xi1) - k_c R(phi)^T dp/dq_i``, with
    ``R(phi)^T dp/dq_i = sum_{k>=i} l_k [cos(phi_k - phi_n), sin(phi_k - phi_n)]`` (the first
    term is the camera's rotation, ``d phi / d q_i = 1``)."""
    n = len(l)
    rel = _camera_frame(l, tr)
    rx = [l[n - 1]]
    ry = [None]
    for k in range(n - 2, -1, -1):
        rx.append(rx[-1] + l[k] * rel[k][0])
        t = l[k] * rel[k][1]
        ry.append(t if ry[-1] is None else ry[-1] + t)
    rx, ry = rx[::-1], ry[::-1]
    row1 = tuple(xi[1] - kc * rx[i] for i in range(n))
    row2 = tuple(-xi[0] if ry[i] is None else -xi[0] - kc * ry[i] for i in range(n))
    return row1, row2


def image_jacobian_rate_terms(kc, l, tr: ArmTrig, dq, dxi):
    """``J'``, the total time derivative of :func:`image_jacobian_terms` along ``q'``
    (n-tuple, rad/s) and the image velocity ``xi'`` (pair, px/s; eq. 7: ``J q' + J_o v_o``):
    column ``i`` is ``(xi2', -xi1') - k_c sum_{k>=i} l_k (Omega_k - Omega_n)
    [-sin(phi_k - phi_n), cos(phi_k - phi_n)]``. Nested ``J'[row][col]`` (px/s/rad)."""
    n = len(l)
    rel = _camera_frame(l, tr)
    Om = cumulative(dq)
    ax, ay = [None], [None]
    for k in range(n - 2, -1, -1):
        w = l[k] * (Om[k] - Om[n - 1])
        tx, ty = -w * rel[k][1], w * rel[k][0]
        ax.append(tx if ax[-1] is None else ax[-1] + tx)
        ay.append(ty if ay[-1] is None else ay[-1] + ty)
    ax, ay = ax[::-1], ay[::-1]
    row1 = tuple(dxi[1] if ax[i] is None else dxi[1] - kc * ax[i] for i in range(n))
    row2 = tuple(-dxi[0] if ay[i] is None else -dxi[0] - kc * ay[i] for i in range(n))
    return row1, row2
