"""The closed loop as one right-hand side (docs/model.md §8), read top to bottom:

camera → velocity filter → fictitious force → impedance filter → controller → plant. Each
stage is a method of the object that owns it: the arm's model
(:class:`~jaxvs.model.robot.ArmModel`), the object's path (:class:`~jaxvs.model.target.Path`),
the obstacle (:class:`~jaxvs.model.impedance.Shape`), the force mode
(:class:`~jaxvs.model.impedance.ForceMode`) and the control law (:class:`~jaxvs.Controller`);
this file only wires them together and never asks which kind it holds.

Two pytrees travel through the time loop: :class:`Params`, the per-run constants computed
once by :func:`derive` (like MJX's ``Model``), and :class:`State` (like MJX's ``Data``): the
joints, the two filters and the law's own state. Both hold one array per scalar component, so
a vmapped batch of runs is a set of contiguous vectors.
"""

from __future__ import annotations
from jax import Array

import functools
from typing import Any, NamedTuple

import jax.numpy as jnp

from .._pytree import components, pairs, pytree_dataclass, static_field
from .._speed import materialize
from ..control.interface import Controller, Reading
from ..model.actuator import saturate_terms
from ..model.camera import rotate_t
from ..model.features import arm_det_scale, mean_pair, project_points, reconstruct_mean, rms_pair
from ..model.filters import velocity_filter_accel
from ..model.impedance import ForceMode, impedance_accel
from ..model.sensor import quantize_terms

STATE_FIELDS = ("q", "dq", "controller", "z", "dz", "xi_o", "dxi_o")
VECTOR_FIELDS = ("q", "dq", "z", "dz", "xi_o", "dxi_o")


def _stack(parts):
    return jnp.stack(jnp.broadcast_arrays(*parts), -1)


def _view(c):
    """A law's state in the user's view (:meth:`jaxvs.Controller.state_view` of the shipped
    laws: a state object with ``stacked``)."""
    return c.stacked() if hasattr(c, "stacked") else c


@pytree_dataclass
class State:
    """Closed-loop state (docs/model.md §8): ``q``, ``dq`` (n) rad, rad/s; ``controller``
    the law's own state (:meth:`jaxvs.Controller.init`: for the paper's law an
    :class:`~jaxvs.control.AdaptiveState` with ``theta_hat`` (7; 3n on a planar arm));
    ``z``, ``dz`` (2) velocity-filter state (m, m/s); ``xi_o``, ``dxi_o`` (2) impedance
    filter output (px, px/s).

    In the time loop each vector field is a tuple of its scalar components (one array each);
    :meth:`stacked` gives the vector view, each field an array ``(..., k)``, which is what
    :attr:`jaxvs.Rollout.final` holds.
    """

    q: Array
    dq: Array
    controller: Any
    z: Array
    dz: Array
    xi_o: Array
    dxi_o: Array

    @property
    def theta_hat(self):
        """The parameter estimate of a law whose state has one (the paper's law)."""
        try:
            return self.controller.theta_hat
        except AttributeError:
            raise AttributeError(f"this law's state ({type(self.controller).__name__}) has no "
                                 f"theta_hat: State.controller is the law's own state") from None

    def stacked(self, law: Controller | None = None) -> "State":
        """The vector view: each vector field an array ``(..., k)`` of its components, the
        law's state in its user view (``law.state_view``)."""
        c = law.state_view(self.controller) if law is not None else _view(self.controller)
        return State(**{n: _stack(getattr(self, n)) for n in VECTOR_FIELDS}, controller=c)

    def unstacked(self, law: Controller | None = None) -> "State":
        """The component view (inverse of :meth:`stacked`)."""
        c = self.controller
        c = law.state_terms(c) if law is not None else (c.unstacked() if hasattr(
            c, "unstacked") else c)
        return State(**{n: pairs(getattr(self, n)) for n in VECTOR_FIELDS}, controller=c)

    def flat(self):
        """Every component of the vector view as one array ``(..., k)``, in field order (the
        law's state leaves flattened in tree order)."""
        import jax
        parts = []
        for n in STATE_FIELDS:
            v = getattr(self, n)
            leaves = jax.tree_util.tree_leaves(_view(v) if n == "controller" else v)
            parts += [jnp.asarray(a) if jnp.ndim(a) else jnp.asarray(a)[..., None]
                      for a in leaves]
        return jnp.concatenate(parts, -1)


@pytree_dataclass
class Params:
    """Per-run constants of the closed loop, from :func:`derive` (docs/model.md §2–§7, §11).

    ``arm`` the arm's model (:class:`~jaxvs.model.robot.ArmModel`, loop form), ``theta`` the
    true parameters (components) and ``theta_step`` those after the payload step at
    ``payload_time`` (s); ``kc`` true and ``kc_hat`` the controller's camera gain (px/m);
    ``path``, ``obstacle`` and ``law`` the scenario's objects in their loop form (vector leaves
    as components); ``xi_d`` pair (px); the filters' gains ``Mm``, ``Bb``, ``Kk`` pairs and
    ``b0``, ``b1``. Real hardware (§11): friction pairs, ``tau_max`` (N m), ``quantize``,
    ``half_view`` (W/2, H/2) px, ``pixel_noise`` (px); with a digital controller,
    ``frame_ticks`` (control ticks per camera frame) and ``latency_ticks`` (int). Feature
    points (§10): ``points`` (m pairs, m) and ``points_xi_d`` (m pairs, px). Static:
    ``force_mode`` (:class:`~jaxvs.model.impedance.ForceMode`), ``hardware`` (the
    real-hardware effects on), ``n_points`` (0: the paper's single point).
    """

    arm: Any
    theta: tuple
    theta_step: tuple
    payload_time: Array
    kc: Array
    kc_hat: Array
    path: Any
    obstacle: Any
    law: Any
    xi_d: tuple
    Mm: tuple
    Bb: tuple
    Kk: tuple
    b0: Array
    b1: Array
    friction_viscous: tuple
    friction_coulomb: tuple
    tau_max: tuple
    quantize: Array
    half_view: tuple
    pixel_noise: Array
    frame_ticks: Array
    latency_ticks: Array
    points: tuple = ()
    points_xi_d: tuple = ()
    force_mode: ForceMode = static_field(default=ForceMode.REFRACTORY)
    hardware: bool = static_field(default=False)
    n_points: int = static_field(default=0)


def derive(scenario) -> Params:
    """:class:`Params` of one (unbatched, or vmapped) scenario."""
    pl, g = scenario.plant, scenario.gains
    th = pl.theta()  # (p,): 7 for the paper's arm, 3n for a planar arm
    pts = {}
    if scenario.pattern is not None:
        pat = scenario.pattern
        pts = dict(points=tuple(pairs(pat.offsets[..., j, :]) for j in range(pat.m)),
                   points_xi_d=tuple(pairs(pat.xi_d[..., j, :]) for j in range(pat.m)),
                   n_points=pat.m)
    sn, tc = scenario.sensor, scenario.control_period
    if tc > 0:  # frame period and latency in whole ticks (validated multiples of tc)
        f = jnp.asarray(sn.frame_rate)
        frame_ticks = jnp.where(f > 0, jnp.round(1.0 / (jnp.where(f > 0, f, 1.0) * tc)), 1.0)
        frame_ticks = frame_ticks.astype(jnp.int32)
        latency_ticks = jnp.round(jnp.asarray(sn.latency) / tc).astype(jnp.int32)
    else:
        frame_ticks = latency_ticks = jnp.zeros((), jnp.int32)
    arm = pl.model()
    if hasattr(arm, "det_scale"):  # a planar arm: the Jacobian measure's normalisation (§14)
        arm = arm.replace(det_scale=arm_det_scale(scenario.camera_model.kc, arm.l,
                                                  pts.get("points", ())))
    return Params(arm=arm, theta=tuple(th[..., i] for i in range(th.shape[-1])),
                  theta_step=tuple(pl.theta_step_terms()), payload_time=pl.payload_time,
                  kc=scenario.camera.kc, kc_hat=scenario.camera_model.kc,
                  path=scenario.path.loop(), obstacle=scenario.obstacle.loop(),
                  law=scenario.controller.loop_form(arm), xi_d=pairs(scenario.xi_d),
                  Mm=components(jnp.asarray(g.Mm), 1), Bb=components(jnp.asarray(g.Bb), 1),
                  Kk=components(jnp.asarray(g.Kk), 1), b0=jnp.asarray(g.b0),
                  b1=jnp.asarray(g.b1), force_mode=ForceMode(scenario.force_mode),
                  hardware=scenario.hardware,
                  friction_viscous=pairs(pl.friction_viscous),
                  friction_coulomb=pairs(pl.friction_coulomb),
                  tau_max=pairs(scenario.actuator.tau_max), quantize=sn.quantize,
                  half_view=pairs(0.5 * sn.image_size), pixel_noise=sn.pixel_noise,
                  frame_ticks=frame_ticks, latency_ticks=latency_ticks, **pts)


def object_position(params: Params, t):
    """The object's position ``s_o(t)`` (pair, m) on the scenario's path."""
    return params.path.position_terms(t)


def reading(P: Params, t, q, dq, tr, xi, c: State, ddxo, ddz, f_img) -> Reading:
    """The :class:`~jaxvs.control.Reading` a law gets: the joints ``q``, ``dq`` and their
    trigonometry ``tr``, the measured image ``xi`` (a pair, or a tuple of pairs for a
    pattern), the filters' states in ``c`` and their accelerations, the fictitious force."""
    if P.n_points:
        e = tuple((d[0] + c.xi_o[0] - xj[0], d[1] + c.xi_o[1] - xj[1])
                  for d, xj in zip(P.points_xi_d, xi))
        xd = P.points_xi_d
    else:
        xd = P.xi_d
        e = (xd[0] + c.xi_o[0] - xi[0], xd[1] + c.xi_o[1] - xi[1])
    return Reading(t=t, q=q, dq=dq, tr=tr, xi=xi, e=e, xi_d=xd, xi_o=c.xi_o, dxi_o=c.dxi_o,
                   ddxi_o=ddxo, v_hat=c.dz, dv_hat=ddz, f_img=f_img, arm=P.arm, kc=P.kc_hat,
                   n_points=P.n_points)


def jacobian_det(P: Params, rd: Reading):
    """The ``det`` of the image Jacobian at the measured image, in the form
    :meth:`~jaxvs.model.robot.ArmModel.det_relative` takes (for a law that does not return
    it): ``det J`` (square), ``sqrt(det J^T J)`` otherwise (over ``m`` for the paper's arm)."""
    return P.arm.jacobian_det(rd.kc, rd.tr, rd.xi if P.n_points else (rd.xi,))


def control(P: Params, rd: Reading, state, held=False):
    """The law's torque (n-tuple), its state's rate (the held part with ``held``) and the
    Jacobian measure's ``det`` at one evaluation (docs/model.md §6–§7, §12)."""
    tau, rate, det = P.law.step_terms(rd, state, held)
    if det is None:
        det = jacobian_det(P, rd)
    return tau, rate, det


def initial_state(params: Params, scenario, noise=(0.0, 0.0)) -> State:
    """Initial state (docs/model.md §4, §8, §11), component view: ``q0, dq0``, the law's
    initial state, ``z' = 0``, ``xi_o = xi_o' = 0`` and ``z`` the object position
    reconstructed with the controller's camera model from the first measured image as
    delivered: the true image plus ``noise`` px, quantised where the scenario quantises (the
    frame of ``t = 0``)."""
    P, arm = params, params.arm
    q0, dq0 = pairs(scenario.q0), pairs(scenario.dq0)
    zero = jnp.zeros_like(q0[0])
    tr = arm.trig(q0)
    p = arm.tip(tr)
    s_o = object_position(params, zero)
    if params.n_points:  # the filter's input for a pattern (§10)
        xis = project_points(params.kc, tr, p, s_o, params.points, arm.project)
        xi = tuple(measure(params, (a + noise[0], b + noise[1])) for a, b in xis)
        z = reconstruct_mean(params.kc_hat, tr, p, xi, params.points, arm.reconstruct)
    else:
        xi = arm.project(params.kc, tr, p, s_o)
        xi = measure(params, (xi[0] + noise[0], xi[1] + noise[1]))
        z = arm.reconstruct(params.kc_hat, tr, p, xi)
    z = (z[0] + zero, z[1] + zero)
    z2 = (zero, zero)
    c0 = State(q=q0, dq=dq0, controller=(), z=z, dz=z2, xi_o=z2, dxi_o=z2)
    _, f_img = sense_obstacle(P, tr, p)
    law0 = P.law.init_terms(reading(P, zero, q0, dq0, tr, xi, c0, z2, z2, f_img))
    return c0.replace(controller=law0)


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


# --- stages shared by the continuous loop (rhs) and the digital controller (jaxvs.sim.digital) ---

def sense_obstacle(P: Params, tr, p):
    """Fictitious force (eq. 1) into the image plane, ``F_img = J_o F`` with the controller's
    camera gain; returns ``(|d|, F_img pair)``. ``|d|`` is signed for a wall (§5)."""
    ob = P.obstacle
    dist, ux, uy = ob.distance_terms(p)
    fx, fy = P.force_mode.force_terms(ob.r, ob.stiffness, dist, ux, uy)
    return dist, rotate_t(*P.arm.camera_angle(tr), P.kc_hat * fx, P.kc_hat * fy)


def filter_accels(P: Params, x: State, s_meas, f_img):
    """Velocity filter (eq. 13) fed ``s_meas`` and impedance filter (eq. 10) driven by
    ``f_img``: ``(z'', xi_o'')`` pairs."""
    ddz = tuple(velocity_filter_accel(P.b0, P.b1, s_meas[i], x.z[i], x.dz[i]) for i in range(2))
    ddxo = tuple(impedance_accel(P.Mm[i], P.Bb[i], P.Kk[i], f_img[i], x.xi_o[i], x.dxi_o[i])
                 for i in range(2))
    return ddz, ddxo


def plant_step(P: Params, t_step) -> Params:
    """``P`` for the plant step that starts at ``t_step`` (s): with real hardware the true
    parameters carry the payload step from the first step whose start is ``>= payload_time``
    (docs/model.md §11: never inside an RK4 step, so that no stage sees a jump)."""
    if not P.hardware:
        return P
    after = t_step >= P.payload_time
    return P.replace(theta=tuple(jnp.where(after, b, a) for a, b in zip(P.theta, P.theta_step)))


def plant_accel(P: Params, tr, dq, tau):
    """The true plant (eq. 2) under the applied torque: saturation and joint friction (§11)
    act here only; the payload step is in ``P.theta`` (:func:`plant_step`). Returns
    ``(applied tau, q'')``."""
    if not P.hardware:  # the paper's ideal plant
        return tau, P.arm.forward_dynamics(P.theta, tr, dq, tau)
    tau = saturate_terms(P.tau_max, tau)
    tau_f = P.arm.friction(P.friction_viscous, P.friction_coulomb, dq)
    return tau, P.arm.forward_dynamics(P.theta, tr, dq, tuple(a - b for a, b in zip(tau, tau_f)))


def measure(P: Params, xi):
    """The image the controller receives: quantised where asked (hardware only)."""
    return quantize_terms(P.quantize, xi) if P.hardware else xi


def rhs_points(P: Params, x: State, t, noise=(0.0, 0.0)):
    """:func:`rhs` for a pattern of feature points (docs/model.md §10); ``noise`` is added
    to every point's image. Outputs: ``xi`` the mean image, ``e`` the RMS error pair. The
    fusion points are :func:`rhs`'s."""
    arm = P.arm
    tr = materialize(arm.trig(x.q))
    p = arm.tip(tr)
    s_o = object_position(P, t)
    xts = project_points(P.kc, tr, p, s_o, P.points, arm.project)
    xis = tuple(measure(P, (a + noise[0], b + noise[1])) for a, b in xts)
    s_meas = reconstruct_mean(P.kc_hat, tr, p, xis, P.points, arm.reconstruct)
    dist, f_img = sense_obstacle(P, tr, p)
    ddz, ddxo = filter_accels(P, x, s_meas, f_img)
    p, xts, xis, ddz, ddxo, dist = materialize((p, xts, xis, ddz, ddxo, dist))
    tau, dlaw, det = control(P, reading(P, t, x.q, x.dq, tr, xis, x, ddxo, ddz, f_img),
                             x.controller)
    tau, ddq = plant_accel(P, tr, x.dq, tau)
    dx = State(q=x.dq, dq=ddq, controller=dlaw, z=x.dz, dz=ddz, xi_o=x.dxi_o, dxi_o=ddxo)
    dx = materialize(dx)
    e = tuple((d[0] + x.xi_o[0] - a, d[1] + x.xi_o[1] - b)
              for d, (a, b) in zip(P.points_xi_d, xts))
    far = tuple(functools.reduce(jnp.maximum, [jnp.abs(xi[i]) for xi in xis]) for i in range(2))
    out = Outputs(xi=mean_pair(xts), e=rms_pair(e), tau=tau, ee=p, target=s_o, clearance=dist,
                  det_rel=arm.det_relative(det, P.kc_hat), xi_meas=far)
    return dx, out


def rhs(params: Params, x: State, t, noise=(0.0, 0.0)):
    """Time derivative of the closed-loop state ``x`` (component view) at time ``t`` (s), the
    paper's continuous loop (on any arm, docs/model.md §14).

    ``noise`` (px) is added to the measured image, held over the step; the true plant's
    parameters are ``params.theta`` (those of the step, :func:`plant_step`). Returns
    ``(dx: State, Outputs)``.
    """
    P = params
    if P.n_points:
        return rhs_points(P, x, t, noise)
    arm = P.arm
    tr = materialize(arm.trig(x.q))

    # Camera in hand (eq. 5): the true image, then the measurement (noise, quantisation).
    p = arm.tip(tr)
    s_o = object_position(P, t)
    xt1, xt2 = arm.project(P.kc, tr, p, s_o)
    xi = measure(P, (xt1 + noise[0], xt2 + noise[1]))

    # Object velocity estimate (eq. 13) from the reconstructed object position; fictitious
    # force (eq. 1) and impedance filter (eq. 10).
    s_meas = arm.reconstruct(P.kc_hat, tr, p, xi)
    dist, f_img = sense_obstacle(P, tr, p)
    ddz, ddxo = filter_accels(P, x, s_meas, f_img)

    (p, xi, ddz, ddxo, dist, xt1, xt2) = materialize((p, xi, ddz, ddxo, dist, xt1, xt2))
    # The control law on the measured image (the paper's: eq. 11–18).
    tau, dlaw, det = control(P, reading(P, t, x.q, x.dq, tr, xi, x, ddxo, ddz, f_img),
                             x.controller)

    # Plant with the true parameters (eq. 2): q'' = H^-1 (tau - C q' - g).
    tau, ddq = plant_accel(P, tr, x.dq, tau)

    dx = State(q=x.dq, dq=ddq, controller=dlaw, z=x.dz, dz=ddz, xi_o=x.dxi_o, dxi_o=ddxo)
    dx = materialize(dx)
    xd1, xd2 = P.xi_d
    out = Outputs(xi=(xt1, xt2), e=(xd1 + x.xi_o[0] - xt1, xd2 + x.xi_o[1] - xt2), tau=tau,
                  ee=p, target=s_o, clearance=dist, det_rel=arm.det_relative(det, P.kc_hat),
                  xi_meas=xi)
    return dx, out
