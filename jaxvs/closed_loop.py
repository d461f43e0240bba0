"""The closed loop as one right-hand side (SPEC §8), read top to bottom:

camera → velocity filter → fictitious force → impedance filter → controller → adaptation →
plant. The state (19 numbers) is ``q, q', theta^, z, z', xi_o, xi_o'``. Internally the state
travels as a flat tuple of 19 scalars (one array per component, so a batch of runs is a set of
contiguous vectors); :class:`State` is the public, vector-valued view.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ._pytree import pytree_dataclass
from .adaptation import adaptation_terms
from .camera import end_effector_terms, rotate, rotate_t
from .controller import reference_terms, torque_terms
from .dynamics import coriolis_h, gravity_terms, inertia_terms, inverse2, theta_from_plant
from .filters import velocity_filter_accel
from .impedance import fictitious_force_terms, impedance_accel, obstacle_distance_terms
from .target import position_terms

N_STATE = 19


def materialize(values, t):
    """Identity that makes XLA compute ``values`` once and store them.

    XLA's CPU fusion copies shared elementwise subexpressions into every consuming fusion; a
    conditional is a fusion boundary, so its operands are computed once. The predicate
    depends only on the (unbatched) time so that ``vmap`` keeps the conditional.
    (``lax.optimization_barrier`` is no substitute: XLA's CPU fusion goes through it.)
    :func:`rhs` uses five per evaluation and the rollout step one; each point trades a few
    extra kernels for less recomputation (measured in ``benchmarks/README.md``).
    """
    never = lambda v: jax.tree_util.tree_map(jnp.zeros_like, v)  # noqa: E731 (t >= 0 always)
    return lax.cond(t > -1.0, lambda v: v, never, values)


@pytree_dataclass
class State:
    """Closed-loop state: ``q`` (2,) rad, ``dq`` (2,) rad/s, ``theta_hat`` (7,),
    ``z``, ``dz`` (2,) velocity-filter state (m, m/s), ``xi_o``, ``dxi_o`` (2,) impedance
    filter output (px, px/s)."""

    q: object
    dq: object
    theta_hat: object
    z: object
    dz: object
    xi_o: object
    dxi_o: object

    def flat(self):
        """The 19 scalar components, in field order."""
        return tuple(a[..., i] for a in (self.q, self.dq, self.theta_hat, self.z, self.dz,
                                        self.xi_o, self.dxi_o) for i in range(a.shape[-1]))

    @classmethod
    def from_flat(cls, x):
        """Inverse of :meth:`flat`."""
        v = lambda a, b: jnp.stack(x[a:b], -1)  # noqa: E731
        return cls(v(0, 2), v(2, 4), v(4, 11), v(11, 13), v(13, 15), v(15, 17), v(17, 19))


class Derived(NamedTuple):
    """Per-run constants computed once before the time loop.

    Vector and matrix leaves the step reads (gains, centres, ``xi_d``) are split here into
    tuples of their scalar entries: under ``vmap`` each entry is then one contiguous vector,
    read by the step without strided access into the ``(batch, 7, 7)`` etc. leaves.
    """

    theta: tuple    # true parameter vector, 7 components
    kc: object      # true camera gain, px/m
    kc_hat: object  # the controller's camera gain, px/m
    gains: object   # scenario.gains with Lambda, K, Gamma, L as nested tuples, Mm, Bb, Kk pairs
    path: object    # scenario.path with its centre as a pair
    obstacle: object  # scenario.obstacle with its centre as a pair
    xi_d: tuple     # desired image point, pair (px)


def _entries(a):
    """The scalar entries of a (per-run) vector or matrix ``a`` as (nested) tuples, so that
    ``_entries(a)[i][j]`` is ``a[i, j]``."""
    if a.ndim == 0:
        return a
    return tuple(_entries(a[i]) for i in range(a.shape[0]))


def derive(scenario) -> Derived:
    """Constants of a run from its (unbatched or vmapped) scenario."""
    th = theta_from_plant(scenario.plant)
    g = scenario.gains
    gains = g.replace(**{k: _entries(jnp.asarray(getattr(g, k)))
                         for k in ("Lambda", "K", "Gamma", "L", "Mm", "Bb", "Kk")})
    pair = lambda v: (v[..., 0], v[..., 1])  # noqa: E731
    return Derived(tuple(th[..., i] for i in range(7)), scenario.camera.kc,
                   scenario.camera_model.kc, gains,
                   scenario.path.replace(center=pair(scenario.path.center)),
                   scenario.obstacle.replace(center=pair(scenario.obstacle.center)),
                   pair(scenario.xi_d))


class Outputs(NamedTuple):
    """Quantities observed at one state (all true, noise-free unless stated)."""

    xi: tuple         # image of the object, px
    e: tuple          # image error xi_r - xi, px
    tau: tuple        # joint torques, N m
    ee: tuple         # end-effector position, m
    target: tuple     # object position, m
    clearance: object  # distance end effector → obstacle surface |d|, m
    det_rel: object   # det J / (k_c² l1 l2): 1 at the image centre with q2 = ±90°, 0 singular


def rhs(scenario, derived: Derived, x, t, noise=(0.0, 0.0)):
    """Time derivative of the flat closed-loop state ``x`` at time ``t`` (s).

    ``noise`` (px) is added to the measured image, held over the step. Returns
    ``(dx, Outputs)``.
    """
    (q1, q2, dq1, dq2, *th_hat) = x[:11]
    z1, z2, dz1, dz2, xo1, xo2, dxo1, dxo2 = x[11:]
    sc, gains, pl = scenario, derived.gains, scenario.plant
    l1, l2, grav = pl.l1, pl.l2, pl.gravity
    s1, c1, s2, c2 = jnp.sin(q1), jnp.cos(q1), jnp.sin(q2), jnp.cos(q2)
    s12, c12 = jnp.sin(q1 + q2), jnp.cos(q1 + q2)
    s1, c1, s2, c2, s12, c12 = materialize((s1, c1, s2, c2, s12, c12), t)

    # Camera in hand (eq. 5): true image, then the measurement.
    px, py = end_effector_terms(l1, l2, s1, c1, s12, c12)
    ox, oy = position_terms(derived.path, t)
    xt1, xt2 = rotate_t(c12, s12, derived.kc * (ox - px), derived.kc * (oy - py))
    xi1, xi2 = xt1 + noise[0], xt2 + noise[1]

    # Object velocity estimate (eq. 13) from the reconstructed object position.
    rx, ry = rotate(c12, s12, xi1 / derived.kc_hat, xi2 / derived.kc_hat)
    ddz1 = velocity_filter_accel(gains.b0, gains.b1, px + rx, z1, dz1)
    ddz2 = velocity_filter_accel(gains.b0, gains.b1, py + ry, z2, dz2)

    # Fictitious force (eq. 1) into the image plane, F_img = J_o F, and the impedance (eq. 10).
    dist, ux, uy = obstacle_distance_terms(derived.obstacle, px, py)
    fx, fy = fictitious_force_terms(sc.obstacle, sc.force_mode, dist, ux, uy)
    fi1, fi2 = rotate_t(c12, s12, derived.kc_hat * fx, derived.kc_hat * fy)
    ddxo1 = impedance_accel(gains.Mm[0], gains.Bb[0], gains.Kk[0], fi1, xo1, dxo1)
    ddxo2 = impedance_accel(gains.Mm[1], gains.Bb[1], gains.Kk[1], fi2, xo2, dxo2)

    (px, py, xi1, xi2, ddz1, ddz2, ddxo1, ddxo2, dist, xt1, xt2) = materialize(
            (px, py, xi1, xi2, ddz1, ddz2, ddxo1, ddxo2, dist, xt1, xt2), t)
    # Control law (eq. 11–17) on the measured image: reference rates qr', qr'', then torque.
    xd1, xd2 = derived.xi_d
    e1, e2 = xd1 + xo1 - xi1, xd2 + xo2 - xi2
    trig = (s1, c2, s2, s12, c12)
    dqr, ddqr, det = materialize(reference_terms(
        gains, derived.kc_hat, l1, l2, trig, (dq1, dq2), (xi1, xi2), (e1, e2), (dxo1, dxo2),
        (ddxo1, ddxo2), (dz1, dz2), (ddz1, ddz2)), t)
    tau, nu, rows = torque_terms(gains, l1, grav, trig, (dq1, dq2), dqr, ddqr, th_hat)

    tau, nu, rows = materialize((tau, nu, rows), t)
    # Adaptation (eq. 18).
    dth = adaptation_terms(gains.Gamma, gains.L, rows, nu, th_hat)

    # Plant with the true parameters (eq. 2): q'' = H^-1 (tau - C q' - g).
    th = derived.theta
    h11, h12, h22 = inertia_terms(th, l1, c2)
    h = coriolis_h(th, l1, s2)
    g1, g2 = gravity_terms(th, l1, grav, s1, s12)
    r1 = tau[0] + h * (dq2 * dq1 + (dq1 + dq2) * dq2) - g1
    r2 = tau[1] - h * dq1 * dq1 - g2
    i11, i12, _, i22, _ = inverse2(h11, h12, h12, h22)
    ddq1, ddq2 = i11 * r1 + i12 * r2, i12 * r1 + i22 * r2

    dx = (dq1, dq2, ddq1, ddq2, *dth, dz1, dz2, ddz1, ddz2, dxo1, dxo2, ddxo1, ddxo2)
    dx = materialize(dx, t)
    out = Outputs(xi=(xt1, xt2), e=(xd1 + xo1 - xt1, xd2 + xo2 - xt2), tau=tau,
                  ee=(px, py), target=(ox, oy), clearance=dist,
                  det_rel=det / (derived.kc_hat ** 2 * l1 * l2))
    return dx, out
