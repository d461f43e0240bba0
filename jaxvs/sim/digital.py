"""A digital controller with a real camera (docs/model.md §11): one control tick.

At each tick ``t_k = k Tc`` the controller reads the joints and the newest camera frame that
has arrived, computes ``tau_k`` (§6) and holds it (zero-order hold) until the next tick; its
own states (the filters' ``z, z', xi_o, xi_o'`` and the law's own state, for the paper's
law ``theta^``) advance over ``[t_k, t_k + Tc]`` with the tick's joints, frame and ``F_img``
held, in one of three forms (``Scenario.control_update``, a :class:`ControlUpdate`):

- ``"rk4"``: one RK4 step of the controller's equations, the law (``Y``, ``nu'``, the
  adaptation input) re-evaluated at every stage from the stage's own controller states;
- ``"rk4_held"``: one RK4 step with the law's input held at its tick value (the law's
  :meth:`~jaxvs.Controller.derivative` minus its :meth:`~jaxvs.Controller.drift`; for the
  paper's law the adaptation input ``Gamma Y^T nu'``, so that only ``-L theta^`` and the
  filters' own dynamics evolve inside the step);
- ``"euler"``: one forward-Euler step, every state advanced by ``Tc`` times its derivative
  at the tick.

A discrete-time law (``Controller.discrete``) advances its own state by its
:meth:`~jaxvs.Controller.update` once per tick instead, the filters by the form.

The plant integrates at ``dt`` under the held, saturated torque (``Tc / dt`` substeps, with
the scenario's integrator).

Camera: a frame is captured every ``frame_ticks`` ticks (frame ``j`` at tick ``j
frame_ticks``): the true image plus noise from ``fold_in(key, j)``, quantised if asked, with
the joint angles at capture. It is checked against the field of view when it is taken (a
frame outside it fails the run at its capture time) and arrives ``latency_ticks`` ticks
later; a ring buffer of ``Scenario.frame_buffer`` frames holds those in flight. At start the
frame of ``t = 0`` is held whatever the latency. The velocity filter is fed the object
reconstructed with the frame's own joints; the control law uses the frame's image with the
current joints. With a pattern of feature points (docs/model.md §10) a frame holds every
point's image (the same noise pair added to each), the filter is fed the mean of their
reconstructions minus the mean offset, and the frame is in view when every point is. On a
planar n-link arm (§14) the kinematics are the arm's model's (``Params.arm``).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .._speed import finite_cotangents, materialize
from ..model.actuator import saturate_terms
from ..model.features import mean_pair, project_points, reconstruct_mean, rms_pair
from .closed_loop import (Outputs, Params, State, control, filter_accels, measure,
                          object_position, plant_accel, plant_step, reading, sense_obstacle)
from .integrators import euler, rk4
from ..model.sensor import in_view_terms
from .status import all_finite


class Frame(NamedTuple):
    """A camera frame: the measured image ``xi`` (pair, px; a tuple of pairs for a pattern)
    and the joints ``q`` (pair, rad; n-tuple for a planar arm) at its capture time."""

    xi: tuple
    q: tuple


def capture(P: Params, q, t, noise) -> Frame:
    """The frame taken at time ``t`` with the arm at ``q`` (true camera, ``noise`` px)."""
    tr = P.arm.trig(q)
    p = P.arm.tip(tr)
    if P.n_points:  # every point of the pattern, the same noise pair on each (§10)
        xts = project_points(P.kc, tr, p, object_position(P, t), P.points, P.arm.project)
        return Frame(tuple(measure(P, (a + noise[0], b + noise[1])) for a, b in xts), tuple(q))
    xt = P.arm.project(P.kc, tr, p, object_position(P, t))
    return Frame(measure(P, (xt[0] + noise[0], xt[1] + noise[1])), tuple(q))


def _select(mask, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(mask, u, v), a, b)


def read_frame(buf, slot):
    """The frame in ring-buffer slot ``slot`` (int)."""
    out = buf[0]
    for s in range(1, len(buf)):
        out = _select(slot == s, buf[s], out)
    return out


def _write(buf, slot, frame, on):
    """``buf`` with ``frame`` written into slot ``slot`` where ``on``."""
    return tuple(_select(on & (slot == s), frame, b) for s, b in enumerate(buf))


def initial_buffer(P: Params, q0, n_slots, noise0) -> tuple:
    """The buffer at start: the frame of ``t = 0`` in every slot."""
    f = capture(P, q0, jnp.zeros_like(q0[0]), noise0)
    return (f,) * n_slots


def frame_object(P: Params, frame: Frame):
    """The object position (pair, m) reconstructed from a frame with its own joints (for a
    pattern the mean of the points' reconstructions minus the mean offset)."""
    ftr = P.arm.trig(frame.q)
    if P.n_points:
        return reconstruct_mean(P.kc_hat, ftr, P.arm.tip(ftr), frame.xi, P.points,
                                P.arm.reconstruct)
    return P.arm.reconstruct(P.kc_hat, ftr, P.arm.tip(ftr), frame.xi)


def controller_rhs(P: Params, tr, dq, c: State, frame: Frame, f_img, t, held=False):
    """Derivative of the controller's own states (the filters' and the law's, in a
    :class:`State` whose ``q, dq`` are the held joint readings) at time ``t`` with the tick's
    inputs held. Returns ``(dc, tau, det J)``; with ``held`` (the ``"rk4_held"`` form) the
    law's rate is its held part (:meth:`jaxvs.Controller.step_terms`)."""
    s_meas = frame_object(P, frame)
    ddz, ddxo = filter_accels(P, c, s_meas, f_img)
    tau, dlaw, det = control(P, reading(P, t, c.q, c.dq, tr, frame.xi, c, ddxo, ddz, f_img),
                             c.controller, held)
    # The stage's derivative is a fusion point (one kernel, ``jaxvs._speed.fusion``), as the
    # continuous loop's ``dx`` is; without it the realistic preset ran 2.7x slower, its four
    # largest kernels 2-3x longer (``docs/history/speed_work.md``).
    dlaw, ddz, ddxo = materialize((dlaw, ddz, ddxo))
    zero = tuple(jnp.zeros_like(d) for d in dq)
    dc = State(q=zero, dq=zero, controller=dlaw, z=c.dz, dz=ddz, xi_o=c.dxi_o, dxi_o=ddxo)
    return dc, tau, det


# The controller's and the plant's right-hand sides, traced once for the integrator's stages
# (a nested ``jit``: XLA inlines it, the program is the same).
# Their inputs' cotangents are kept finite (``jaxvs._speed.guard``).
_controller_rhs = jax.jit(lambda P, tr, dq, c, frame, f_img, t, held=False: controller_rhs(
    *finite_cotangents((P, tr, dq, c, frame, f_img)), t, held), static_argnums=7)


def held_rhs(P: Params, c: State, s_meas, f_img, drive):
    """Derivative of the controller's states in the ``"rk4_held"`` form: the filters' own
    dynamics (eq. 13, eq. 10, fed the tick's ``s_meas`` and ``F_img``) and the law's held
    ``drive`` plus its :meth:`~jaxvs.Controller.drift` (for the paper's law ``theta^' = u -
    L theta^`` with the tick's adaptation input ``u = Gamma Y^T nu'``)."""
    ddz, ddxo = filter_accels(P, c, s_meas, f_img)
    rate = P.law.held_rate_terms(drive, c.controller, P.arm)
    zero = tuple(jnp.zeros_like(d) for d in c.dq)
    return State(q=zero, dq=zero, controller=rate, z=c.dz, dz=ddz, xi_o=c.dxi_o, dxi_o=ddxo)


_held_rhs = jax.jit(lambda P, c, s_meas, f_img, u: held_rhs(
    *finite_cotangents((P, c, s_meas, f_img, u))))


class ControlUpdate(str, enum.Enum):
    """How a digital controller's states advance over a tick (static
    ``Scenario.control_update``; its string value is accepted wherever one is given;
    docs/model.md §11): ``RK4`` (``"rk4"``, the default: the law re-evaluated at every RK4
    stage), ``RK4_HELD`` (``"rk4_held"``: the law's input held at its tick value) or
    ``EULER`` (``"euler"``: one forward-Euler step). Irrelevant in the continuous loop."""

    RK4 = "rk4"
    RK4_HELD = "rk4_held"
    EULER = "euler"

    __str__ = str.__str__
    __format__ = str.__format__

    @property
    def filter_method(self) -> str:
        """The method the filters step with in this form (``"rk4"`` or ``"euler"``)."""
        return "euler" if self is ControlUpdate.EULER else "rk4"

    def advance(self, P: Params, tr, x: State, frame: Frame, f_img, t, tc):
        """The controller's states after the tick ``[t, t + tc]`` in this form, and the
        tick's ``(tau, det J)``."""

        def f(c, s):
            dc, tau, det = _controller_rhs(P, tr, x.dq, c, frame, f_img, s)
            return dc, (tau, det)

        if self is ControlUpdate.RK4:
            return rk4(f, x, t, tc)
        if self is ControlUpdate.EULER:
            return euler(f, x, t, tc)
        du, tau, det = _controller_rhs(P, tr, x.dq, x, frame, f_img, t, True)
        s_meas = frame_object(P, frame)
        c_next, _ = rk4(lambda c, s: (_held_rhs(P, c, s_meas, f_img, du.controller), None), x,
                        t, tc)
        return c_next, (tau, det)


CONTROL_UPDATES = tuple(u.value for u in ControlUpdate)


def advance_controller(P: Params, update, tr, x: State, frame: Frame, f_img, t, tc):
    """The controller's states after the tick ``[t, t + tc]`` in the form ``update`` (a
    :class:`ControlUpdate` or its string value), and the tick's ``(tau, det J)``. A
    discrete-time law's own state takes its :meth:`~jaxvs.Controller.update` instead."""
    c_next, (tau, det) = ControlUpdate(update).advance(P, tr, x, frame, f_img, t, tc)
    if P.law.discrete:
        s_meas = frame_object(P, frame)
        ddz, ddxo = filter_accels(P, x, s_meas, f_img)
        rd = reading(P, t, x.q, x.dq, tr, frame.xi, x, ddxo, ddz, f_img)
        c_next = c_next.replace(controller=P.law.update_terms(rd, x.controller, tc))
    return c_next, (tau, det)


class PlantState(NamedTuple):
    """The plant's part of the state during the substeps (pairs)."""

    q: tuple
    dq: tuple


def observe_plant(P: Params, y: PlantState, xi_o, tau_a, t) -> Outputs:
    """What a plant step shows: the true image and error (with the tick's ``xi_o``), the
    applied torque ``tau_a``, end effector, object and clearance (``det_rel``, ``xi_meas``:
    NaN, they belong to the tick). For a pattern, the mean image and the RMS error pair
    over the points (docs/model.md §10)."""
    tr = P.arm.trig(y.q)
    p = P.arm.tip(tr)
    s_o = object_position(P, t)
    if P.n_points:
        xts = project_points(P.kc, tr, p, s_o, P.points, P.arm.project)
        dist, _ = sense_obstacle(P, tr, p)
        e = rms_pair(tuple((d[0] + xi_o[0] - a, d[1] + xi_o[1] - b)
                           for d, (a, b) in zip(P.points_xi_d, xts)))
        nan = jnp.full_like(dist, jnp.nan)
        return Outputs(xi=mean_pair(xts), e=e, tau=tau_a, ee=p, target=s_o, clearance=dist,
                       det_rel=nan, xi_meas=(nan, nan))
    xt = P.arm.project(P.kc, tr, p, s_o)
    dist, _ = sense_obstacle(P, tr, p)
    xd1, xd2 = P.xi_d
    e = (xd1 + xi_o[0] - xt[0], xd2 + xi_o[1] - xt[1])
    nan = jnp.full_like(dist, jnp.nan)
    return Outputs(xi=xt, e=e, tau=tau_a, ee=p, target=s_o, clearance=dist, det_rel=nan,
                   xi_meas=(nan, nan))


@jax.jit
def _plant_ddq(P: Params, y: PlantState, tau_a):
    P, y, tau_a = finite_cotangents((P, y, tau_a))
    return plant_accel(P, P.arm.trig(y.q), y.dq, tau_a)[1]


def tick(P: Params, integrate, update, tc, dt, substeps, x: State, buf, k, noise_of, fold,
         acc):
    """One control tick from state ``x`` (component view) and frame buffer ``buf`` at tick
    index ``k`` (int32). ``integrate`` is the plant's integrator step, ``update`` the
    controller's form (:class:`ControlUpdate`). ``noise_of(j)`` is the noise pair of frame
    ``j`` (``None``: no noise); ``fold(acc, out, t, ok=True, span=True)`` folds a plant step's
    observation into the metrics ``acc``: not at all where not ``ok``, and where not
    ``span`` into the maxima and minima only (the integrals weight it zero).

    Returns ``(x_next, buf_next, acc, det_rel, in_view)``: the singularity measure of the
    tick's Jacobian and whether the frame taken at this tick (if one is) shows the object;
    when it does not, the run fails at this tick (its capture time ``t_j``) and the metrics
    cover ``[0, t_j]`` (docs/model.md §11): the state at ``t_j`` counts in the maxima and
    minima, as a run's final state does, and no plant step of the tick counts in the
    integrals, which are the left-rectangle sums over the steps of ``[0, t_j)``.
    """
    t = k.astype(jnp.result_type(tc, x.q[0])) * tc
    n_slots = len(buf)
    # Camera: capture every frame_ticks ticks, deliver the newest frame that has arrived.
    j_now, phase = jnp.divmod(k, P.frame_ticks)
    if noise_of is None:
        noise = (0.0, 0.0)
    else:
        # The frame's noise is drawn at capture ticks only: a conditional wherever the frame
        # rate is the same for all runs of a batch (under ``vmap`` with per-run frame rates
        # both branches run and one is selected, as before).
        zero = jnp.zeros((), x.q[0].dtype)
        noise = lax.cond(phase == 0, noise_of, lambda j: (zero, zero), j_now)
        # The noise pair is a fusion point (one kernel, ``jaxvs._speed.fusion``): without it
        # a batch with per-run frame rates ran 1.5x slower (``docs/history/speed_work.md``).
        noise = materialize(noise)
    taken = capture(P, x.q, t, noise)
    buf = _write(buf, j_now % n_slots, taken, phase == 0)
    j_del = jnp.maximum(k - P.latency_ticks, 0) // P.frame_ticks
    frame = read_frame(buf, j_del % n_slots)
    # The field of view is checked on the frame as delivered, when it is taken (§11); for a
    # pattern every point must be in view.
    in_view = ((phase != 0) | _frame_in_view(P, taken.xi) if P.hardware else True)

    # Controller: tau_k from the tick's readings; its states advance over [t, t + tc].
    tr = P.arm.trig(x.q)
    _, f_img = sense_obstacle(P, tr, P.arm.tip(tr))
    c_next, (tau, det) = advance_controller(P, update, tr, x, frame, f_img, t, tc)
    tau_a = saturate_terms(P.tau_max, tau) if P.hardware else tau

    # Plant: substeps at dt under the held torque, each step observed for the metrics.
    y0 = PlantState(x.q, x.dq)

    def sub(carry, i, first=False):
        y, acc = carry
        s = t + i.astype(t.dtype) * dt
        if first:
            # The tick's start: the state the step began from. When a frame taken now lost the
            # object, the run ends here (at t_j): the state counts in the maxima and minima,
            # the step that starts at t_j not in the integrals.
            acc = fold(acc, observe_plant(P, y, x.xi_o, tau_a, s), s, span=in_view)
        else:
            # A substep after the plant overflowed inside the tick is not observed (the run
            # fails at the tick's end): its observation is taken at the tick's start state and
            # weighted zero, so that neither the metrics nor their gradients see the overflow.
            # Nor is one after a frame taken at this tick lost the object (the run fails at
            # the tick's start, the capture time).
            ok = all_finite(y)
            y_obs = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), y, y0)
            acc = fold(acc, observe_plant(P, y_obs, x.xi_o, tau_a, s), s, ok & in_view)
        Ps = plant_step(P, s)  # the payload step acts from a step's start (§11)
        y, _ = integrate(lambda y, _s: (PlantState(y.dq, _plant_ddq(Ps, y, tau_a)), None),
                         y, s, dt)
        return (y, acc), None

    carry = sub((y0, acc), jnp.int32(0), first=True)[0]
    if substeps > 1:
        carry, _ = lax.scan(sub, carry, jnp.arange(1, substeps, dtype=jnp.int32))
    y, acc = carry
    # The plant's state after the substeps is a fusion point of its own (one kernel,
    # ``jaxvs._speed.fusion``); left to XLA, the substeps' RK4 landed in the step's last
    # kernel beside the controller's update, and the realistic preset ran 2.4x slower
    # (``docs/history/speed_work.md``).
    y = materialize(y)
    x_next = c_next.replace(q=y.q, dq=y.dq)
    return x_next, buf, acc, P.arm.det_relative(det, P.kc_hat), in_view


def _frame_in_view(P: Params, xi):
    """Whether a frame's point (every point of a pattern) lies inside the image."""
    if not P.n_points:
        return in_view_terms(P.half_view[0], P.half_view[1], xi)
    ok = in_view_terms(P.half_view[0], P.half_view[1], xi[0])
    for xj in xi[1:]:
        ok = ok & in_view_terms(P.half_view[0], P.half_view[1], xj)
    return ok
