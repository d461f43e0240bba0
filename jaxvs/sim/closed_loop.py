"""The closed loop as one right-hand side (docs/model.md §8), read top to bottom:

camera → velocity filter → fictitious force → impedance filter → controller → adaptation →
plant. Each stage is a function of its concept module (the same function the public vector
form of that module wraps); this file only wires them together.

Two pytrees travel through the time loop: :class:`Params`, the per-run constants computed
once by :func:`derive` (like MJX's ``Model``), and :class:`State`, the 19 state components
(like MJX's ``Data``; ``8 + 5n`` for a planar n-link arm). Both hold one array per scalar
component, so a vmapped batch of runs is a set of contiguous vectors.

The plant kind is static (``Params.n_links``: 0 for the paper's :class:`jaxvs.Plant`, ``n``
for a :class:`jaxvs.PlanarArm`, docs/model.md §14). Every stage that depends on it goes
through the dispatch functions below (:func:`joint_trig`, :func:`tip`, :func:`camera_angle`,
:func:`image_of`, :func:`rebuild_of`, :func:`det_relative`) or branches in Python on
``P.n_links`` (the control law, the plant); the paper's arm keeps its closed forms and its
program.
"""

from __future__ import annotations
from jax import Array

import functools
from typing import NamedTuple

import jax.numpy as jnp

from .._speed import materialize
from .._pytree import components, pytree_dataclass, static_field
from ..model import arm
from ..model.adaptation import (adaptation_input_terms, adaptation_terms,
                                arm_adaptation_input_terms, arm_adaptation_terms)
from ..model.camera import project_terms, reconstruct_terms, rotate_t
from ..model.controller import (GAIN_SHAPES, arm_ibvs_torque_terms, arm_torque_terms,
                                ibvs_torque_terms, reference_terms, torque_terms)
from ..model.actuator import saturate_terms
from ..model.dynamics import (forward_dynamics_terms, friction_terms, theta_after_step,
                              theta_from_plant)
from ..model.features import (arm_det_scale, arm_reference_terms, mean_pair, project_points,
                              reconstruct_mean, reference_points_terms, rms_pair)
from ..model.filters import velocity_filter_accel
from ..model.impedance import (fictitious_force_terms, impedance_accel, obstacle_distance_terms,
                        wall_distance_terms)
from ..model.kinematics import Trig, end_effector_terms, trig
from ..model.sensor import quantize_terms
from ..model.target import line_position_terms, position_terms

STATE_SIZES = {"q": 2, "dq": 2, "theta_hat": 7, "z": 2, "dz": 2, "xi_o": 2, "dxi_o": 2}


@pytree_dataclass
class State:
    """Closed-loop state (docs/model.md §8): ``q`` (2) rad, ``dq`` (2) rad/s, ``theta_hat``
    (7), ``z``, ``dz`` (2) velocity-filter state (m, m/s), ``xi_o``, ``dxi_o`` (2) impedance
    filter output (px, px/s). A planar n-link arm (§14): ``q``, ``dq`` (n), ``theta_hat``
    (3n).

    In the time loop each field is a tuple of its scalar components (one array each);
    :meth:`stacked` gives the vector view, each field an array ``(..., k)``, which is what
    :attr:`jaxvs.Rollout.final` holds.
    """

    q: Array
    dq: Array
    theta_hat: Array
    z: Array
    dz: Array
    xi_o: Array
    dxi_o: Array

    def stacked(self) -> "State":
        """The vector view: each field an array ``(..., k)`` of its components."""
        return State(*(jnp.stack(jnp.broadcast_arrays(*getattr(self, n)), -1)
                       for n in STATE_SIZES))

    def unstacked(self) -> "State":
        """The component view (inverse of :meth:`stacked`)."""
        return State(*(_parts(getattr(self, n)) for n in STATE_SIZES))

    def flat(self):
        """All 19 components (``8 + 5n`` for an n-link arm) of the vector view as one array
        ``(..., 19)``, in field order."""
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
    ``b0``, ``b1``. Real hardware (docs/model.md §11): ``theta_step`` (7) the true parameters
    after the payload step at ``payload_time`` (s), friction pairs, ``tau_max`` pair (N m),
    ``quantize``, ``half_view`` (W/2, H/2) px, ``pixel_noise`` (px); with a digital
    controller, ``frame_ticks`` (control ticks per camera frame) and ``latency_ticks`` (int).
    Feature points (§10): ``points`` (m pairs, m) and ``points_xi_d`` (m pairs, px).
    Static: ``force_mode``, ``controller``, ``hardware`` (the real-hardware effects on),
    ``n_points`` (0: the paper's single point), ``obstacle_kind`` and ``path_kind`` (§4–§5);
    ``obstacle_normal`` (pair) only for a wall, ``path_direction`` (pair) only for a line
    path (empty otherwise, so the default program is unchanged).

    A planar n-link arm (docs/model.md §14; static ``n_links = n``, 0 for the paper's
    :class:`jaxvs.Plant`): ``theta``, ``theta_step`` 3n components, ``l`` the n link lengths
    (m) in place of ``l1``, ``l2`` (``None``), ``K`` n×n, ``Gamma``, ``L`` arrays (..., 3n,
    3n) (:func:`jaxvs.model.adaptation.matrix_apply`), friction
    and ``tau_max`` n-tuples, and ``det_scale`` the normalisation of the Jacobian measure
    (:func:`jaxvs.model.features.arm_det_scale`).
    """

    theta: tuple
    l1: Array
    l2: Array
    gravity: Array
    kc: Array
    kc_hat: Array
    path_center: tuple
    path_radius: Array
    path_omega: Array
    path_phase: Array
    obstacle_center: tuple
    obstacle_radius: Array
    obstacle_r: Array
    obstacle_stiffness: Array
    xi_d: tuple
    Lambda: tuple
    K: tuple
    Gamma: tuple
    L: tuple
    Mm: tuple
    Bb: tuple
    Kk: tuple
    b0: Array
    b1: Array
    theta_step: tuple
    payload_time: Array
    friction_viscous: tuple
    friction_coulomb: tuple
    tau_max: tuple
    quantize: Array
    half_view: tuple
    pixel_noise: Array
    frame_ticks: Array
    latency_ticks: Array
    force_mode: str = static_field(default="refractory")
    controller: str = static_field(default="adaptive")
    hardware: bool = static_field(default=False)
    points: tuple = ()
    points_xi_d: tuple = ()
    n_points: int = static_field(default=0)
    obstacle_kind: str = static_field(default="circle")
    obstacle_normal: tuple = ()
    path_kind: str = static_field(default="circle")
    path_direction: tuple = ()
    l: tuple = ()
    det_scale: Array = None
    n_links: int = static_field(default=0)


def _pair(v):
    return v[..., 0], v[..., 1]


def _parts(v):
    """The components of the trailing axis of ``v`` (``_pair`` for a pair)."""
    return tuple(v[..., i] for i in range(jnp.shape(v)[-1]))


def _theta_after_step(pl):
    """The true parameters after the payload step, for either plant kind."""
    if isinstance(pl, arm.PlanarArm):
        return arm.theta_after_step(pl)
    return theta_after_step(pl)


def derive(scenario) -> Params:
    """:class:`Params` of one (unbatched, or vmapped) scenario."""
    th = theta_from_plant(scenario.plant)  # (7,) or, for a PlanarArm, (3n,)
    g, pl, path, obs = scenario.gains, scenario.plant, scenario.path, scenario.obstacle
    planar = isinstance(pl, arm.PlanarArm)
    gains = {k: components(jnp.asarray(getattr(g, k)), len(s)) for k, s in GAIN_SHAPES.items()
             if not (planar and k in ("Gamma", "L"))}
    pts = {}
    if scenario.pattern is not None:
        pat = scenario.pattern
        pts = dict(points=tuple(_pair(pat.offsets[..., j, :]) for j in range(pat.m)),
                   points_xi_d=tuple(_pair(pat.xi_d[..., j, :]) for j in range(pat.m)),
                   n_points=pat.m)
    sn, tc = scenario.sensor, scenario.control_period
    if tc > 0:  # frame period and latency in whole ticks (validated multiples of tc)
        f = jnp.asarray(sn.frame_rate)
        frame_ticks = jnp.where(f > 0, jnp.round(1.0 / (jnp.where(f > 0, f, 1.0) * tc)), 1.0)
        frame_ticks = frame_ticks.astype(jnp.int32)
        latency_ticks = jnp.round(jnp.asarray(sn.latency) / tc).astype(jnp.int32)
    else:
        frame_ticks = latency_ticks = jnp.zeros((), jnp.int32)
    shapes = dict(obstacle_kind=obs.kind, path_kind=path.kind)  # §4–§5; default: circles
    if obs.kind == "wall":
        shapes["obstacle_normal"] = _pair(obs.normal)
    if path.kind == "line":
        shapes["path_direction"] = _pair(path.direction)
    kin = dict(l1=None, l2=None) if planar else dict(l1=pl.l1, l2=pl.l2)
    if planar:  # docs/model.md §14: the link lengths replace l1, l2
        lengths = _parts(pl.l)
        kin.update(l=lengths, n_links=len(lengths), det_scale=arm_det_scale(
            scenario.camera_model.kc, lengths, pts.get("points", ())))
        # Gamma, L (3n × 3n) as arrays: one matrix-vector product each (adaptation.matrix_apply)
        gains.update(Gamma=jnp.asarray(g.Gamma), L=jnp.asarray(g.L))
    return Params(theta=tuple(th[..., i] for i in range(th.shape[-1])),
                  gravity=pl.gravity, kc=scenario.camera.kc, kc_hat=scenario.camera_model.kc,
                  path_center=_pair(path.center), path_radius=path.radius,
                  path_omega=path.omega, path_phase=path.phase,
                  obstacle_center=_pair(obs.center), obstacle_radius=obs.radius,
                  obstacle_r=obs.r, obstacle_stiffness=obs.stiffness,
                  xi_d=_pair(scenario.xi_d), force_mode=scenario.force_mode,
                  controller=scenario.controller, hardware=scenario.hardware,
                  theta_step=tuple(_theta_after_step(pl)), payload_time=pl.payload_time,
                  friction_viscous=_parts(pl.friction_viscous),
                  friction_coulomb=_parts(pl.friction_coulomb),
                  tau_max=_parts(scenario.actuator.tau_max), quantize=sn.quantize,
                  half_view=_pair(0.5 * sn.image_size), pixel_noise=sn.pixel_noise,
                  frame_ticks=frame_ticks, latency_ticks=latency_ticks, **pts, **gains,
                  **shapes, **kin)


def object_position(params: Params, t):
    """The object's position ``s_o(t)`` (pair, m) on the scenario's path."""
    if params.path_kind == "line":
        return line_position_terms(params.path_center, params.path_direction,
                                   params.path_radius, params.path_omega, params.path_phase, t)
    return position_terms(params.path_center, params.path_radius, params.path_omega,
                          params.path_phase, t)


def initial_state(params: Params, scenario, noise=(0.0, 0.0)) -> State:
    """Initial state (docs/model.md §4, §8, §11), component view: ``q0, dq0, theta_hat0``,
    ``z' = 0``, ``xi_o = xi_o' = 0`` and ``z`` the object position reconstructed with the
    controller's camera model from the first measured image as delivered: the true image plus
    ``noise`` px, quantised where the scenario quantises (the frame of ``t = 0``)."""
    q0, dq0 = _parts(scenario.q0), _parts(scenario.dq0)
    zero = jnp.zeros_like(q0[0])
    tr = joint_trig(params, q0)
    p = tip(params, tr)
    s_o = object_position(params, zero)
    if params.n_points:  # the filter's input for a pattern (§10)
        xis = project_points(params.kc, tr, p, s_o, params.points, image_of(params))
        xis = tuple(measure(params, (a + noise[0], b + noise[1])) for a, b in xis)
        z = reconstruct_mean(params.kc_hat, tr, p, xis, params.points, rebuild_of(params))
    else:
        xi = image_of(params)(params.kc, tr, p, s_o)
        xi = measure(params, (xi[0] + noise[0], xi[1] + noise[1]))
        z = rebuild_of(params)(params.kc_hat, tr, p, xi)
    th = tuple(scenario.theta_hat0[..., i] for i in range(jnp.shape(scenario.theta_hat0)[-1]))
    return State(q=q0, dq=dq0, theta_hat=th, z=(z[0] + zero, z[1] + zero), dz=(zero, zero),
                 xi_o=(zero, zero), dxi_o=(zero, zero))


class Outputs(NamedTuple):
    """Quantities observed at one state (all true, noise-free unless stated); pairs."""

    xi: tuple         # image of the object, px
    e: tuple          # image error xi_r - xi, px
    tau: tuple        # applied joint torques (after saturation), N m
    ee: tuple         # end-effector position, m
    target: tuple     # object position, m
    clearance: Array  # distance end effector → obstacle surface |d|, m
    det_rel: Array   # det J / (k_c² l1 l2): 1 at the image centre with q2 = ±90°, 0 singular
    xi_meas: tuple    # the image the controller sees (noise, quantisation), px


# --- the plant kind (static ``P.n_links``): the paper's Plant or a PlanarArm (§14) -----------

def joint_trig(P: Params, q):
    """Sines and cosines of the joints ``q`` (a tuple): a :class:`Trig` for the paper's arm,
    an :class:`~jaxvs.model.arm.ArmTrig` (absolute angles) for a planar arm."""
    return arm.arm_trig(q) if P.n_links else trig(*q)


def tip(P: Params, tr):
    """The end effector (= camera) position ``p(q)`` (pair, m; docs/model.md §1, §14)."""
    return arm.end_effector_terms(P.l, tr) if P.n_links else end_effector_terms(P.l1, P.l2, tr)


def camera_angle(P: Params, tr):
    """``(cos phi, sin phi)`` of the camera angle (``q1 + q2``; ``phi_n`` for a planar arm)."""
    return arm.camera_angle_terms(tr) if P.n_links else (tr.c12, tr.s12)


def image_of(P: Params):
    """The projection ``(kc, tr, p, s) -> xi`` (eq. 5) of the plant kind."""
    return arm.project_terms if P.n_links else project_terms


def rebuild_of(P: Params):
    """The reconstruction ``(kc, tr, p, xi) -> p + R(phi) xi / kc`` of the plant kind."""
    return arm.reconstruct_terms if P.n_links else reconstruct_terms


def det_relative(P: Params, det):
    """The Jacobian measure the run records and checks (docs/model.md §8.5): ``det J /
    (k_c^ l1 l2)`` for the paper's arm (the control law's ``det``), ``det / det_scale`` for a
    planar arm (:func:`jaxvs.model.features.arm_det_scale`)."""
    if P.n_links:
        return det / P.det_scale
    return det / (P.kc_hat ** 2 * P.l1 * P.l2)


# --- stages shared by the continuous loop (rhs) and the digital controller (jaxvs.sim.digital) ---

def sense_obstacle(P: Params, tr: Trig, p):
    """Fictitious force (eq. 1) into the image plane, ``F_img = J_o F`` with the controller's
    camera gain; returns ``(|d|, F_img pair)``. ``|d|`` is signed for a wall (§5)."""
    if P.obstacle_kind == "wall":
        dist, ux, uy = wall_distance_terms(P.obstacle_center, P.obstacle_normal, p)
    else:
        dist, ux, uy = obstacle_distance_terms(P.obstacle_center, P.obstacle_radius, p)
    fx, fy = fictitious_force_terms(P.force_mode, P.obstacle_r, P.obstacle_stiffness, dist,
                                    ux, uy)
    return dist, rotate_t(*camera_angle(P, tr), P.kc_hat * fx, P.kc_hat * fy)


def filter_accels(P: Params, x: State, s_meas, f_img):
    """Velocity filter (eq. 13) fed ``s_meas`` and impedance filter (eq. 10) driven by
    ``f_img``: ``(z'', xi_o'')`` pairs."""
    ddz = tuple(velocity_filter_accel(P.b0, P.b1, s_meas[i], x.z[i], x.dz[i]) for i in range(2))
    ddxo = tuple(impedance_accel(P.Mm[i], P.Bb[i], P.Kk[i], f_img[i], x.xi_o[i], x.dxi_o[i])
                 for i in range(2))
    return ddz, ddxo


def control_law(P: Params, tr: Trig, x: State, xi, ddxo, ddz, split=False):
    """Control law (eq. 11–17) on the measured image ``xi`` and adaptation (eq. 18); the IBVS
    baseline when ``P.controller == "ibvs"`` (§12). Returns ``(tau, theta^', det J)``; with
    ``split``, ``(tau, Gamma Y^T nu', det J)``: the adaptation input without the leakage
    ``-L theta^`` (for a controller that holds it over a tick, docs/model.md §11). A planar
    arm (``P.n_links``) takes :func:`arm_control_law`."""
    if P.n_links:
        return arm_control_law(P, tr, x, xi, ddxo, ddz, split)
    th_hat = x.theta_hat
    if P.n_points:  # m feature points: the least-squares law (§10); xi a tuple of pairs
        e = tuple((d[0] + x.xi_o[0] - xj[0], d[1] + x.xi_o[1] - xj[1])
                  for d, xj in zip(P.points_xi_d, xi))
        dqr, ddqr, det = reference_points_terms(P.Lambda, P.kc_hat, P.l1, P.l2, x.q, x.dq, xi,
                                                e, x.dxi_o, ddxo, x.dz, ddz)
        det = jnp.sqrt(jnp.abs(det)) / P.n_points  # |det J| when m = 1
    else:
        xd1, xd2 = P.xi_d
        e1, e2 = xd1 + x.xi_o[0] - xi[0], xd2 + x.xi_o[1] - xi[1]
        dqr, ddqr, det = materialize(reference_terms(
            P.Lambda, P.kc_hat, P.l1, P.l2, tr, x.dq, xi, (e1, e2), x.dxi_o, ddxo, x.dz, ddz))
    if P.controller == "ibvs":  # kinematic baseline: no feed-forward, no adaptation (§12)
        tau, _ = ibvs_torque_terms(P.K, P.l1, P.gravity, tr, x.dq, dqr, th_hat)
        return tau, [jnp.zeros_like(a) for a in th_hat], det
    tau, nu, rows = torque_terms(P.K, P.l1, P.gravity, tr, x.dq, dqr, ddqr, th_hat)
    tau, nu, rows = materialize((tau, nu, rows))
    if split:
        return tau, adaptation_input_terms(P.Gamma, rows, nu), det
    return tau, adaptation_terms(P.Gamma, P.L, rows, nu, th_hat), det


def arm_control_law(P: Params, tr, x: State, xi, ddxo, ddz, split=False):
    """:func:`control_law` on a planar n-link arm (docs/model.md §14): the law of §10
    (:func:`jaxvs.model.features.arm_reference_terms`: the square law for one point on two
    links, the least-squares law otherwise), ``tau = K nu' + Y theta^`` (eq. 15) with the
    arm's regressor, eq. (18) in 3n components; IBVS with the arm's gravity model. ``xi`` is a
    pair (one point) or a tuple of pairs (``P.n_points``). Returns ``(tau, theta^' or
    Gamma Y^T nu', det)``, ``det`` as :func:`det_relative` takes it."""
    th_hat = x.theta_hat
    if P.n_points:
        xis = xi
        e = tuple((d[0] + x.xi_o[0] - xj[0], d[1] + x.xi_o[1] - xj[1])
                  for d, xj in zip(P.points_xi_d, xi))
    else:
        xis = (xi,)
        e = ((P.xi_d[0] + x.xi_o[0] - xi[0], P.xi_d[1] + x.xi_o[1] - xi[1]),)
    dqr, ddqr, det = arm_reference_terms(P.Lambda, P.kc_hat, P.l, tr, x.dq, xis, e, x.dxi_o,
                                         ddxo, x.dz, ddz)
    if 2 * len(xis) != P.n_links:  # least squares: det(J^T J) -> sqrt, as the pattern path
        det = jnp.sqrt(jnp.abs(det))
    dqr, ddqr, det = materialize((dqr, ddqr, det))
    if P.controller == "ibvs":  # kinematic baseline: no feed-forward, no adaptation (§12)
        tau, _ = arm_ibvs_torque_terms(P.K, P.l, P.gravity, tr, x.dq, dqr, th_hat)
        return tau, [jnp.zeros_like(a) for a in th_hat], det
    tau, nu, rows = materialize(arm_torque_terms(P.K, P.l, P.gravity, tr, x.dq, dqr, ddqr,
                                                 th_hat))
    if split:
        return tau, arm_adaptation_input_terms(P.Gamma, rows, nu), det
    return tau, arm_adaptation_terms(P.Gamma, P.L, rows, nu, th_hat), det


def plant_step(P: Params, t_step) -> Params:
    """``P`` for the plant step that starts at ``t_step`` (s): with real hardware the true
    parameters carry the payload step from the first step whose start is ``>= payload_time``
    (docs/model.md §11: never inside an RK4 step, so that no stage sees a jump)."""
    if not P.hardware:
        return P
    after = t_step >= P.payload_time
    return P.replace(theta=tuple(jnp.where(after, b, a) for a, b in zip(P.theta, P.theta_step)))


def plant_accel(P: Params, tr: Trig, dq, tau):
    """The true plant (eq. 2) under the applied torque: saturation and joint friction (§11)
    act here only; the payload step is in ``P.theta`` (:func:`plant_step`). Returns
    ``(applied tau, q'')``."""
    if P.n_links:  # a planar arm (docs/model.md §14)
        if P.hardware:
            tau = saturate_terms(P.tau_max, tau)
            tau_f = arm.friction_terms(P.friction_viscous, P.friction_coulomb, dq)
            tau_p = tuple(a - b for a, b in zip(tau, tau_f))
        else:
            tau_p = tau
        return tau, arm.forward_dynamics_terms(P.theta, P.l, P.gravity, tr, dq, tau_p)
    if not P.hardware:  # the paper's ideal plant
        return tau, forward_dynamics_terms(P.theta, P.l1, P.gravity, tr, dq, tau)
    tau = saturate_terms(P.tau_max, tau)
    tau_f = friction_terms(P.friction_viscous, P.friction_coulomb, dq)
    return tau, forward_dynamics_terms(P.theta, P.l1, P.gravity, tr, dq,
                                       (tau[0] - tau_f[0], tau[1] - tau_f[1]))


def measure(P: Params, xi):
    """The image the controller receives: quantised where asked (hardware only)."""
    return quantize_terms(P.quantize, xi) if P.hardware else xi


def rhs_points(P: Params, x: State, t, noise=(0.0, 0.0)):
    """:func:`rhs` for a pattern of feature points (docs/model.md §10); ``noise`` is added
    to every point's image. Outputs: ``xi`` the mean image, ``e`` the RMS error pair. The
    fusion points are :func:`rhs`'s."""
    tr = materialize(joint_trig(P, x.q))
    p = tip(P, tr)
    s_o = object_position(P, t)
    xts = project_points(P.kc, tr, p, s_o, P.points, image_of(P))
    xis = tuple(measure(P, (a + noise[0], b + noise[1])) for a, b in xts)
    s_meas = reconstruct_mean(P.kc_hat, tr, p, xis, P.points, rebuild_of(P))
    dist, f_img = sense_obstacle(P, tr, p)
    ddz, ddxo = filter_accels(P, x, s_meas, f_img)
    p, xts, xis, ddz, ddxo, dist = materialize((p, xts, xis, ddz, ddxo, dist))
    tau, dth, det = control_law(P, tr, x, xis, ddxo, ddz)
    tau, ddq = plant_accel(P, tr, x.dq, tau)
    dx = State(q=x.dq, dq=ddq, theta_hat=tuple(dth), z=x.dz, dz=ddz, xi_o=x.dxi_o,
               dxi_o=ddxo)
    dx = materialize(dx)
    e = tuple((d[0] + x.xi_o[0] - a, d[1] + x.xi_o[1] - b)
              for d, (a, b) in zip(P.points_xi_d, xts))
    far = tuple(functools.reduce(jnp.maximum, [jnp.abs(xi[i]) for xi in xis]) for i in range(2))
    out = Outputs(xi=mean_pair(xts), e=rms_pair(e), tau=tau, ee=p, target=s_o, clearance=dist,
                  det_rel=det_relative(P, det), xi_meas=far)
    return dx, out


def rhs(params: Params, x: State, t, noise=(0.0, 0.0)):
    """Time derivative of the closed-loop state ``x`` (component view) at time ``t`` (s), the
    paper's continuous loop (on either plant kind, docs/model.md §14).

    ``noise`` (px) is added to the measured image, held over the step; the true plant's
    parameters are ``params.theta`` (those of the step, :func:`plant_step`). Returns
    ``(dx: State, Outputs)``.
    """
    P = params
    if P.n_points:
        return rhs_points(P, x, t, noise)
    tr = materialize(joint_trig(P, x.q))

    # Camera in hand (eq. 5): the true image, then the measurement (noise, quantisation).
    p = tip(P, tr)
    s_o = object_position(P, t)
    xt1, xt2 = image_of(P)(P.kc, tr, p, s_o)
    xi = measure(P, (xt1 + noise[0], xt2 + noise[1]))

    # Object velocity estimate (eq. 13) from the reconstructed object position; fictitious
    # force (eq. 1) and impedance filter (eq. 10).
    s_meas = rebuild_of(P)(P.kc_hat, tr, p, xi)
    dist, f_img = sense_obstacle(P, tr, p)
    ddz, ddxo = filter_accels(P, x, s_meas, f_img)

    (p, xi, ddz, ddxo, dist, xt1, xt2) = materialize((p, xi, ddz, ddxo, dist, xt1, xt2))
    # Control law (eq. 11–17) on the measured image, adaptation (eq. 18).
    tau, dth, det = control_law(P, tr, x, xi, ddxo, ddz)

    # Plant with the true parameters (eq. 2): q'' = H^-1 (tau - C q' - g).
    tau, ddq = plant_accel(P, tr, x.dq, tau)

    dx = State(q=x.dq, dq=ddq, theta_hat=tuple(dth), z=x.dz, dz=ddz, xi_o=x.dxi_o,
               dxi_o=ddxo)
    dx = materialize(dx)
    xd1, xd2 = P.xi_d
    out = Outputs(xi=(xt1, xt2), e=(xd1 + x.xi_o[0] - xt1, xd2 + x.xi_o[1] - xt2), tau=tau,
                  ee=p, target=s_o, clearance=dist, det_rel=det_relative(P, det), xi_meas=xi)
    return dx, out
