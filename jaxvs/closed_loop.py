"""The closed loop as one right-hand side (docs/model.md §8), read top to bottom:

camera → velocity filter → fictitious force → impedance filter → controller → adaptation →
plant. Each stage is a function of its concept module (the same function the public vector
form of that module wraps); this file only wires them together.

Two pytrees travel through the time loop: :class:`Params`, the per-run constants computed
once by :func:`derive` (like MJX's ``Model``), and :class:`State`, the 19 state components
(like MJX's ``Data``). Both hold one array per scalar component, so a vmapped batch of runs is
a set of contiguous vectors.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._fusion import materialize
from ._pytree import components, pytree_dataclass, static_field
from .adaptation import adaptation_terms
from .camera import project_terms, reconstruct_terms, rotate_t
from .controller import GAIN_SHAPES, ibvs_torque_terms, reference_terms, torque_terms
from .dynamics import forward_dynamics_terms, theta_from_plant
from .filters import velocity_filter_accel
from .impedance import fictitious_force_terms, impedance_accel, obstacle_distance_terms
from .kinematics import end_effector_terms, trig
from .target import position_terms

STATE_SIZES = {"q": 2, "dq": 2, "theta_hat": 7, "z": 2, "dz": 2, "xi_o": 2, "dxi_o": 2}


@pytree_dataclass
class State:
    """Closed-loop state (docs/model.md §8): ``q`` (2) rad, ``dq`` (2) rad/s, ``theta_hat``
    (7), ``z``, ``dz`` (2) velocity-filter state (m, m/s), ``xi_o``, ``dxi_o`` (2) impedance
    filter output (px, px/s).

    In the time loop each field is a tuple of its scalar components (one array each);
    :meth:`stacked` gives the vector view, each field an array ``(..., k)``, which is what
    :attr:`jaxvs.Rollout.final` holds.
    """

    q: object
    dq: object
    theta_hat: object
    z: object
    dz: object
    xi_o: object
    dxi_o: object

    def stacked(self) -> "State":
        """The vector view: each field an array ``(..., k)`` of its components."""
        return State(*(jnp.stack(jnp.broadcast_arrays(*getattr(self, n)), -1)
                       for n in STATE_SIZES))

    def unstacked(self) -> "State":
        """The component view (inverse of :meth:`stacked`)."""
        return State(*(tuple(getattr(self, n)[..., i] for i in range(k))
                       for n, k in STATE_SIZES.items()))

    def flat(self):
        """All 19 components of the vector view as one array ``(..., 19)``, in field order."""
        return jnp.concatenate([jnp.asarray(getattr(self, n)) for n in STATE_SIZES], -1)


@pytree_dataclass
class Params:
    """Per-run constants of the closed loop, from :func:`derive` (docs/model.md §2–§7).

    Every field is a scalar array or a (nested) tuple of them: ``theta`` (7) true
    parameters; ``l1``, ``l2`` (m), ``gravity`` (m/s²); ``kc`` true and ``kc_hat`` the
    controller's camera gain (px/m); the object path (``path_center`` pair, m;
    ``path_radius`` m, ``path_omega`` rad/s, ``path_phase`` rad); the obstacle
    (``obstacle_center`` pair, ``obstacle_radius``, activation distance ``obstacle_r`` m,
    ``obstacle_stiffness``); ``xi_d`` pair (px); the gains with matrices as nested tuples of
    entries (``Lambda``, ``K`` 2×2, ``Gamma``, ``L`` 7×7), ``Mm``, ``Bb``, ``Kk`` pairs and
    ``b0``, ``b1``. Static: ``force_mode``, ``controller``.
    """

    theta: tuple
    l1: object
    l2: object
    gravity: object
    kc: object
    kc_hat: object
    path_center: tuple
    path_radius: object
    path_omega: object
    path_phase: object
    obstacle_center: tuple
    obstacle_radius: object
    obstacle_r: object
    obstacle_stiffness: object
    xi_d: tuple
    Lambda: tuple
    K: tuple
    Gamma: tuple
    L: tuple
    Mm: tuple
    Bb: tuple
    Kk: tuple
    b0: object
    b1: object
    force_mode: str = static_field(default="refractory")
    controller: str = static_field(default="adaptive")


def _pair(v):
    return v[..., 0], v[..., 1]


def derive(scenario) -> Params:
    """:class:`Params` of one (unbatched, or vmapped) scenario."""
    th = theta_from_plant(scenario.plant)
    g, pl, path, obs = scenario.gains, scenario.plant, scenario.path, scenario.obstacle
    gains = {k: components(jnp.asarray(getattr(g, k)), len(s)) for k, s in GAIN_SHAPES.items()}
    return Params(theta=tuple(th[..., i] for i in range(7)), l1=pl.l1, l2=pl.l2,
                  gravity=pl.gravity, kc=scenario.camera.kc, kc_hat=scenario.camera_model.kc,
                  path_center=_pair(path.center), path_radius=path.radius,
                  path_omega=path.omega, path_phase=path.phase,
                  obstacle_center=_pair(obs.center), obstacle_radius=obs.radius,
                  obstacle_r=obs.r, obstacle_stiffness=obs.stiffness,
                  xi_d=_pair(scenario.xi_d), force_mode=scenario.force_mode,
                  controller=scenario.controller, **gains)


def object_position(params: Params, t):
    """The object's position ``s_o(t)`` (pair, m) on the scenario's path."""
    return position_terms(params.path_center, params.path_radius, params.path_omega,
                          params.path_phase, t)


def initial_state(params: Params, scenario, noise=(0.0, 0.0)) -> State:
    """Initial state (docs/model.md §4, §8), component view: ``q0, dq0, theta_hat0``,
    ``z' = 0``, ``xi_o = xi_o' = 0`` and ``z`` the object position reconstructed from the
    first measured image (true camera, plus ``noise`` px) with the controller's camera model."""
    q0, dq0 = _pair(scenario.q0), _pair(scenario.dq0)
    zero = jnp.zeros_like(q0[0])
    tr = trig(*q0)
    p = end_effector_terms(params.l1, params.l2, tr)
    xi = project_terms(params.kc, tr, p, object_position(params, zero))
    z = reconstruct_terms(params.kc_hat, tr, p, (xi[0] + noise[0], xi[1] + noise[1]))
    th = tuple(scenario.theta_hat0[..., i] for i in range(7))
    return State(q=q0, dq=dq0, theta_hat=th, z=(z[0] + zero, z[1] + zero), dz=(zero, zero),
                 xi_o=(zero, zero), dxi_o=(zero, zero))


class Outputs(NamedTuple):
    """Quantities observed at one state (all true, noise-free unless stated); pairs."""

    xi: tuple         # image of the object, px
    e: tuple          # image error xi_r - xi, px
    tau: tuple        # joint torques, N m
    ee: tuple         # end-effector position, m
    target: tuple     # object position, m
    clearance: object  # distance end effector → obstacle surface |d|, m
    det_rel: object   # det J / (k_c² l1 l2): 1 at the image centre with q2 = ±90°, 0 singular


def rhs(params: Params, x: State, t, noise=(0.0, 0.0)):
    """Time derivative of the closed-loop state ``x`` (component view) at time ``t`` (s).

    ``noise`` (px) is added to the measured image, held over the step. Returns
    ``(dx: State, Outputs)``.
    """
    P = params
    (dq1, dq2), th_hat = x.dq, x.theta_hat
    tr = materialize(trig(*x.q), t)

    # Camera in hand (eq. 5): the true image, then the measurement.
    p = end_effector_terms(P.l1, P.l2, tr)
    s_o = object_position(P, t)
    xt1, xt2 = project_terms(P.kc, tr, p, s_o)
    xi1, xi2 = xt1 + noise[0], xt2 + noise[1]

    # Object velocity estimate (eq. 13) from the reconstructed object position.
    rx, ry = reconstruct_terms(P.kc_hat, tr, p, (xi1, xi2))
    ddz1 = velocity_filter_accel(P.b0, P.b1, rx, x.z[0], x.dz[0])
    ddz2 = velocity_filter_accel(P.b0, P.b1, ry, x.z[1], x.dz[1])

    # Fictitious force (eq. 1) into the image plane, F_img = J_o F, and the impedance (eq. 10).
    dist, ux, uy = obstacle_distance_terms(P.obstacle_center, P.obstacle_radius, p)
    fx, fy = fictitious_force_terms(P.force_mode, P.obstacle_r, P.obstacle_stiffness, dist,
                                    ux, uy)
    fi1, fi2 = rotate_t(tr.c12, tr.s12, P.kc_hat * fx, P.kc_hat * fy)
    ddxo1 = impedance_accel(P.Mm[0], P.Bb[0], P.Kk[0], fi1, x.xi_o[0], x.dxi_o[0])
    ddxo2 = impedance_accel(P.Mm[1], P.Bb[1], P.Kk[1], fi2, x.xi_o[1], x.dxi_o[1])

    (p, xi1, xi2, ddz1, ddz2, ddxo1, ddxo2, dist, xt1, xt2) = materialize(
        (p, xi1, xi2, ddz1, ddz2, ddxo1, ddxo2, dist, xt1, xt2), t)
    # Control law (eq. 11–17) on the measured image: reference rates qr', qr'', then torque.
    xd1, xd2 = P.xi_d
    e1, e2 = xd1 + x.xi_o[0] - xi1, xd2 + x.xi_o[1] - xi2
    dqr, ddqr, det = materialize(reference_terms(
        P.Lambda, P.kc_hat, P.l1, P.l2, tr, x.dq, (xi1, xi2), (e1, e2), x.dxi_o,
        (ddxo1, ddxo2), x.dz, (ddz1, ddz2)), t)
    if P.controller == "ibvs":  # kinematic baseline: no feed-forward, no adaptation (§12)
        tau, _ = ibvs_torque_terms(P.K, P.l1, P.gravity, tr, x.dq, dqr, th_hat)
        dth = [jnp.zeros_like(a) for a in th_hat]
    else:
        tau, nu, rows = torque_terms(P.K, P.l1, P.gravity, tr, x.dq, dqr, ddqr, th_hat)
        tau, nu, rows = materialize((tau, nu, rows), t)
        # Adaptation (eq. 18).
        dth = adaptation_terms(P.Gamma, P.L, rows, nu, th_hat)

    # Plant with the true parameters (eq. 2): q'' = H^-1 (tau - C q' - g).
    ddq = forward_dynamics_terms(P.theta, P.l1, P.gravity, tr, x.dq, tau)

    dx = State(q=(dq1, dq2), dq=ddq, theta_hat=tuple(dth), z=x.dz, dz=(ddz1, ddz2),
               xi_o=x.dxi_o, dxi_o=(ddxo1, ddxo2))
    dx = materialize(dx, t)
    out = Outputs(xi=(xt1, xt2), e=(xd1 + x.xi_o[0] - xt1, xd2 + x.xi_o[1] - xt2), tau=tau,
                  ee=p, target=s_o, clearance=dist,
                  det_rel=det / (P.kc_hat ** 2 * P.l1 * P.l2))
    return dx, out
