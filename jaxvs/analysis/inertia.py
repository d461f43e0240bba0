"""The extremes of an arm's inertia matrix over all joint angles, for the constants of the
Section 5 checks (``beta_1 = ½ sup_q sigma_max(H)`` and ``lam_H = inf_q lambda_min(H)``,
docs/model.md §13–§14).

:func:`extremes` searches any arm's :class:`~jaxvs.model.robot.ArmModel` (a grid over the
relative angles refined by a pattern search: ``H`` of a planar arm does not depend on ``q1``);
:func:`inertia_extremes` is the same for a planar arm's arrays ``theta`` (..., 3n) and ``l``
(..., n), :func:`sup_inertia_eig` for an arm object. :func:`two_link_extremes` is the closed
form of the paper's two-link arm (extremes at ``q2 = 0, pi``), against which the search is
checked.
"""

from __future__ import annotations
from jax import Array

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import pairs
from ..errors import ScenarioError
from ..model.dynamics import inertia_terms as two_link_inertia_terms
from ..model.planar.model import PlanarModel


class InertiaExtremes(NamedTuple):
    """``lam_max = max_q lambda_max(H(q))`` (= ``sup_q sigma_max(H)``, H being symmetric
    positive definite) and ``lam_min = min_q lambda_min(H(q))`` (kg m²), with joint vectors
    ``q_max``, ``q_min`` (n,) where they are attained (``q1 = 0``: H does not depend on it)."""

    lam_max: Array
    lam_min: Array
    q_max: Array
    q_min: Array


def default_grid_points(n: int) -> int:
    """Points per relative angle of the coarse grid: about 4096 grid points in all, at least
    8 per angle, even (so that 0 and pi are grid points)."""
    k = max(8, int(np.floor(4096.0 ** (1.0 / max(n - 1, 1)) + 1e-9)))
    return k - (k % 2)


def _mat(rows):
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*r), -1) for r in rows], -2)


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _extremes_one(model, th, points, rounds, starts):
    d = model.n - 1
    thc = pairs(th)
    dtype = jnp.result_type(th, *jax.tree_util.tree_leaves(model))

    def eig(r):                                            # r: (..., d) relative angles
        q = (jnp.zeros(r.shape[:-1], dtype),) + tuple(r[..., i] for i in range(d))
        ev = jnp.linalg.eigvalsh(_mat(model.inertia(thc, model.trig(q))))
        return ev[..., -1], ev[..., 0]

    h0 = 2.0 * np.pi / points
    axis = -np.pi + h0 * np.arange(points)
    grid = jnp.asarray(np.stack(np.meshgrid(*([axis] * d), indexing="ij"), -1).reshape(-1, d),
                       dtype)
    lmax, lmin = eig(grid)
    offs = jnp.asarray(np.stack(np.meshgrid(*([np.arange(-2, 3)] * d), indexing="ij"),
                                -1).reshape(-1, d), dtype)

    mid = (offs.shape[0] - 1) // 2                          # the zero offset (the centre)

    def refine(centre, sign):
        def body(i, carry):
            c, h = carry
            cand = c + h * offs
            val = sign * eig(cand)[0 if sign > 0 else 1]
            best = jnp.argmax(val)
            moved = val[best] > val[mid]
            return cand[best], jnp.where(moved, h, 0.5 * h)
        c, _ = jax.lax.fori_loop(0, rounds, body, (centre, jnp.asarray(0.5 * h0, dtype)))
        return c, eig(c)[0 if sign > 0 else 1]

    k = min(starts, grid.shape[0])
    out = []
    for sign, vals in ((1.0, lmax), (-1.0, lmin)):
        _, idx = jax.lax.top_k(sign * vals, k)
        cs, vs = jax.vmap(lambda c: refine(c, sign))(grid[idx])
        best = jnp.argmax(sign * vs)
        out.append((vs[best], jnp.concatenate([jnp.zeros((1,), dtype), cs[best]])))
    (vmax, qmax), (vmin, qmin) = out
    return vmax, vmin, qmax, qmin


def extremes(model, theta, points: int | None = None, rounds: int = 64,
             starts: int = 4) -> InertiaExtremes:
    """Extremes of the eigenvalues of ``H(q; theta)`` over all ``q`` for the arm model
    ``model`` (an :class:`~jaxvs.model.robot.ArmModel`: ``Arm.model()``; leaves may carry
    batch axes) and the parameter vector ``theta`` (..., p); jit/vmap-able.

    Method: ``H`` depends on ``q2 ... qn`` only (2 pi periodic). (1) A coarse grid of
    ``points`` values per relative angle on ``[-pi, pi)`` (default
    :func:`default_grid_points`: about 4096 points in all; even, so that 0 and pi are on it),
    ``eigvalsh`` at each point. (2) From each of the ``starts`` best grid points, ``rounds``
    rounds of a pattern search: a local grid of 5 points per angle, spacing ``h`` (first
    ``h0 / 2``, ``h0 = 2 pi / points``: it spans ``±h0``), around the current point; move to
    its best point if that improves on the current one, otherwise halve ``h``. The value
    improves monotonically and the point converges to a local extreme (``h`` ends below
    ``h0 / 2^k`` after k halvings; the default 64 rounds leave ``h`` at rounding level, or the
    search still walking along a flat valley). It finds the global extreme when one of the
    best coarse points lies in its basin (extremes narrower than the grid spacing could be
    missed). For two links the extremes are at ``q2 = 0, pi`` (:func:`two_link_extremes`),
    both grid points. ``eigvalsh`` of H also gives ``sigma_max``: H is symmetric positive
    definite.
    """
    theta = jnp.asarray(theta)
    n = model.n
    pts = default_grid_points(n) if points is None else int(points)
    if pts < 2:
        raise ScenarioError(f"points must be an integer >= 2, got {points!r}")
    f = lambda m, t: _extremes_one(m, t, pts, int(rounds), int(starts))  # noqa: E731
    leaves = [jnp.asarray(a) for a in jax.tree_util.tree_leaves(model)]
    batch = jnp.broadcast_shapes(theta.shape[:-1], *(a.shape for a in leaves))
    p = theta.shape[-1]
    theta = jnp.broadcast_to(theta, batch + (p,)).reshape((-1, p))
    flat = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), batch).reshape(-1),
                                  model)
    vmax, vmin, qmax, qmin = jax.vmap(f)(flat, theta)
    return InertiaExtremes(vmax.reshape(batch), vmin.reshape(batch),
                           qmax.reshape(batch + (n,)), qmin.reshape(batch + (n,)))


def inertia_extremes(theta, l, points: int | None = None, rounds: int = 64,
                     starts: int = 4) -> InertiaExtremes:
    """:func:`extremes` of a planar n-link arm (docs/model.md §14) given by its parameter
    vector ``theta`` (..., 3n) and link lengths ``l`` (..., n)."""
    theta, l = jnp.asarray(theta), jnp.asarray(l)
    n = l.shape[-1]
    if theta.shape[-1] != 3 * n:
        raise ScenarioError(f"theta must have 3n = {3 * n} entries, got {theta.shape[-1]}")
    model = PlanarModel(l=pairs(l), g=jnp.zeros((), l.dtype))
    return extremes(model, theta, points, rounds, starts)


def sup_inertia_eig(arm, **kwargs):
    """``sup_q sigma_max(H(q))`` (kg m², shape ``(...)``) of the arm ``arm`` (any
    :class:`~jaxvs.model.robot.Arm`, payload folded in), by :func:`extremes` (grid plus local
    refinement; ``kwargs`` as there)."""
    return extremes(arm.model(), arm.theta(), **kwargs).lam_max


def two_link_extremes(theta, l1):
    """``(sup_q lambda_max(H), inf_q lambda_min(H))`` of the paper's 2 × 2 inertia (kg m²)
    for the parameter vector ``theta`` (7 components) and ``l1``, in closed form: ``H``
    depends on ``q`` only through ``cos q2`` and is affine in it; ``lambda_max`` is convex and
    ``lambda_min`` concave in a symmetric matrix, so both extremes lie at ``cos q2 = ±1``."""
    lmax, lmin = [], []
    for c in (1.0, -1.0):
        h11, h12, h22 = two_link_inertia_terms(theta, l1, c)
        m, r = 0.5 * (h11 + h22), jnp.sqrt(0.25 * (h11 - h22) ** 2 + h12 ** 2)
        lmax.append(m + r)
        lmin.append(m - r)
    return jnp.maximum(*lmax), jnp.minimum(*lmin)
