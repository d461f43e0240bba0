"""Camera in hand (paper eq. 5–7; docs/model.md §3).

The optical axis is normal to the motion plane; the object moves in a parallel plane at depth
``Z``; the camera frame turns with link 2 (``phi = q1 + q2``). With ``k_c = alpha f / Z``
(px per metre) the image of the object point is::

    xi  = k_c R(phi)^T (s_o - p(q))                                  (eq. 5)
    xi' = J q' + J_o v_o                                             (eq. 7)

Closed forms (derived from the above, checked against autodiff and finite differences in
``tests/test_camera.py``), with ``c2 = cos q2``, ``s2 = sin q2``::

    J   = [[xi2 - k_c (l1 c2 + l2),  xi2 - k_c l2],
           [-xi1 + k_c l1 s2,        -xi1        ]]
    J_o = k_c R(phi)^T
    J'  = [[xi2' + k_c l1 s2 q2',  xi2'],  [-xi1' + k_c l1 c2 q2',  -xi1']]
    J_o' v = phi' (J_o v)_⊥,  (a, b)_⊥ = (b, -a)
"""

from __future__ import annotations
from jax.typing import ArrayLike

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from .kinematics import Trig, end_effector, end_effector_terms, trig  # noqa: F401


@pytree_dataclass
class Camera:
    """Pinhole camera: focal length ``focal`` (m), ``scale`` alpha (px/m), ``depth`` Z (m)."""

    focal: ArrayLike = 0.008
    scale: ArrayLike = 72727.0
    depth: ArrayLike = 0.5

    SHAPES = {}
    RULES = {"focal": "positive", "scale": "positive", "depth": "positive"}

    @property
    def kc(self):
        """Image gain ``alpha f / Z`` in px per metre of in-plane offset."""
        return self.scale * self.focal / self.depth


# --- stages of the closed loop (scalar form: one array per component) ------------------------

def rotate_t(c, s, x, y):
    """``R(phi)^T (x, y)`` given ``c, s = cos phi, sin phi``."""
    return c * x + s * y, -s * x + c * y


def rotate(c, s, x, y):
    """``R(phi) (x, y)``."""
    return c * x - s * y, s * x + c * y


def project_terms(kc, tr: Trig, p, s_o):
    """Image ``xi = k_c R(phi)^T (s_o - p)`` (eq. 5) of the object at ``s_o`` seen from the
    end effector at ``p`` (pairs, m); returns a pair (px)."""
    return rotate_t(tr.c12, tr.s12, kc * (s_o[0] - p[0]), kc * (s_o[1] - p[1]))


def reconstruct_terms(kc, tr: Trig, p, xi):
    """Object position from an image point and the joints, ``p + R(phi) xi / k_c`` (docs/model.md
    §3), with the camera gain ``kc`` the controller assumes; returns a pair (m)."""
    rx, ry = rotate(tr.c12, tr.s12, xi[0] / kc, xi[1] / kc)
    return p[0] + rx, p[1] + ry


def image_jacobian_terms(kc, l1, l2, c2, s2, xi1, xi2):
    """Entries ``(J11, J12, J21, J22)`` of ``J = d xi / d q`` at image point ``xi``."""
    return xi2 - kc * (l1 * c2 + l2), xi2 - kc * l2, -xi1 + kc * l1 * s2, -xi1


def image_jacobian_rate_terms(kc, l1, c2, s2, dq2, dxi1, dxi2):
    """Entries of ``J'`` given ``q2'`` and the image velocity ``xi'``."""
    return dxi2 + kc * l1 * s2 * dq2, dxi2, -dxi1 + kc * l1 * c2 * dq2, -dxi1


# --- public vector functions (shapes (..., 2) and (..., 2, 2)) -------------------------------

def _trig(q):
    return trig(q[..., 0], q[..., 1])


def _pair(v):
    return v[..., 0], v[..., 1]


def project(plant, camera: Camera, q, s_o):
    """Image ``xi`` (px) of the object at ``s_o`` (m) seen from joint angles ``q``, ``(..., 2)``."""
    tr = _trig(q)
    p = end_effector_terms(plant.l1, plant.l2, tr)
    return jnp.stack(jnp.broadcast_arrays(*project_terms(camera.kc, tr, p, _pair(s_o))), -1)


def image_jacobian(plant, camera: Camera, q, s_o):
    """``J = d xi / d q`` (px/rad), shape ``(..., 2, 2)``."""
    xi = project(plant, camera, q, s_o)
    j11, j12, j21, j22 = image_jacobian_terms(camera.kc, plant.l1, plant.l2, jnp.cos(q[..., 1]),
                                              jnp.sin(q[..., 1]), xi[..., 0], xi[..., 1])
    return jnp.stack([jnp.stack([j11, j12], -1), jnp.stack([j21, j22], -1)], -2)


def object_jacobian(camera: Camera, q):
    """``J_o = d xi / d s_o = k_c R(phi)^T`` (px/m), shape ``(..., 2, 2)``."""
    phi = q[..., 0] + q[..., 1]
    c, s = jnp.cos(phi), jnp.sin(phi)
    m = jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)
    return jnp.asarray(camera.kc)[..., None, None] * m


def image_jacobian_rate(plant, camera: Camera, q, dq, s_o, v_o):
    """``J'``: total time derivative of ``J`` along ``(q', v_o)``, shape ``(..., 2, 2)``."""
    dxi = (jnp.einsum("...ij,...j->...i", image_jacobian(plant, camera, q, s_o), dq)
           + jnp.einsum("...ij,...j->...i", object_jacobian(camera, q), v_o))
    j11, j12, j21, j22 = image_jacobian_rate_terms(camera.kc, plant.l1, jnp.cos(q[..., 1]),
                                                   jnp.sin(q[..., 1]), dq[..., 1],
                                                   dxi[..., 0], dxi[..., 1])
    return jnp.stack([jnp.stack([j11, j12], -1), jnp.stack([j21, j22], -1)], -2)


def object_jacobian_rate(camera: Camera, q, dq):
    """``J_o'``: time derivative of ``J_o`` along ``q'``, shape ``(..., 2, 2)``."""
    phi = q[..., 0] + q[..., 1]
    dphi = dq[..., 0] + dq[..., 1]
    c, s = jnp.cos(phi), jnp.sin(phi)
    m = jnp.stack([jnp.stack([-s, c], -1), jnp.stack([-c, -s], -1)], -2)
    return jnp.asarray(camera.kc * dphi)[..., None, None] * m


def reconstruct_object(plant, camera: Camera, q, xi):
    """Object position from the image and the joints, ``s_o = p(q) + R(phi) xi / k_c`` (m)."""
    tr = _trig(q)
    p = end_effector_terms(plant.l1, plant.l2, tr)
    return jnp.stack(jnp.broadcast_arrays(*reconstruct_terms(camera.kc, tr, p, _pair(xi))), -1)
