"""Section 5 of the paper, checked numerically along a run (docs/model.md §9, §13).

Along the saved states of ``simulate(sc, save_every=k)`` (:meth:`jaxvs.Rollout.states`) this
module evaluates the closed-loop right-hand side :func:`jaxvs.sim.closed_loop.rhs` (vmapped over
time) and rebuilds the controller's reference rates from the same stage functions, so that
every time derivative below is exact (``jax.jvp`` along the true state derivative), not a
finite difference::

    nu'      = qr' - q'                                           (eq. 16)
    V        = ½ nu'^T H(q) nu' + ½ theta~^T Gamma^-1 theta~      (eq. 22)
                                        (theta~ = theta - theta^)
    D qr'    = d/dt qr'(x(t), t)       (jvp along (x', 1): the true object velocity enters
                                        through the image, the estimate v_o^ through z')
    eps      = H (qr'' - D qr')        (exact gap between the controller's qr'' and D qr')
    eps_p    = H J^-1 Lambda J_o (v_o - v_o^)                     (the paper's approximation)
    residual = H nu'' + (K + C) nu' - Y(q, q', qr'', qr') theta~ + eps        (eq. 21)

``qr'`` depends on the object through the image only (``xi``, hence ``J``, ``e``), so
``D qr'`` holds the true object velocity (the time derivative of the circle path) and no
acceleration; ``eps_p`` takes ``v_o`` from the same path. With an exact camera model the two
``eps`` differ by one term the paper drops:
``eps - eps_p = H J^-1 (qr1' + qr2') (w2, -w1)``, ``w = J_o (v_o - v_o^)`` (:attr:`Trace.
eps_rotation`): the controller's ``J'`` is taken along the *estimated* image velocity, and
``J`` depends on the image point through its rotation column. The residual of eq. (21) is an
identity of the closed loop, so with jvp derivatives it vanishes to rounding;
:func:`identity_residual_fd` evaluates it with a finite-difference ``nu''`` along the saved
trajectory instead, where it measures integration and differencing error.

The constants of eq. (26)–(30), the choice of ``delta, eta`` and the envelope are
:mod:`jaxvs.analysis.bounds`' (re-exported here: :func:`constants`, :func:`tightest`,
:func:`envelope`, :func:`violations`).

Everything is a pure JAX function of one run's :class:`~jaxvs.Rollout` and
:class:`~jaxvs.Scenario`; ``jax.vmap`` both for a batch (:func:`analyze_batch` does, after
checking the concrete scenarios). Only the paper's law (``Scenario.controller`` a
:class:`jaxvs.AdaptiveLaw`, not a subclass, whose methods may change the law) with a
symmetric positive definite ``Gamma`` is covered (:class:`TheoryError` otherwise); under
tracing an invalid ``Gamma`` gives NaN. A singular ``L`` (``mu = 0``, e.g. ``L = 0``) is
outside the argument: the bound is then reported as absent (``bounded = False``, envelope and
bound ``+inf``). The quantities are those of the noise-free loop; runs with image noise are
refused.

**Any arm** (docs/model.md §13–§14): every quantity comes from the arm's model
(:class:`~jaxvs.model.robot.ArmModel`, ``Scenario.plant.model()``: the paper's closed forms or
a :class:`~jaxvs.PlanarArm` of n = 2 or 3 links), with or without a pattern of feature points
(the least-squares law of docs/model.md §10): its ``H``, ``C``, ``Y`` and the law's reference
rates (:meth:`~jaxvs.model.robot.ArmModel.reference`). ``eps_paper`` is ``H J^+ (Lambda J_o
(v_o - v_o^))_j`` (``J^+ = J^-1`` for one point on two links, ``(J^T J)^-1 J^T`` otherwise)
and ``eps_rotation`` the effect of the estimated image velocity on ``J'``; both are
``jax.jvp``s of the law's ``qr'`` (in the errors ``e_j``, along ``J_o (v_o - v_o^)``, and in
the images ``xi_j``, along ``-J_o (v_o - v_o^)``), so that with an exact camera ``eps =
eps_paper + eps_rotation`` to rounding (for one point on the paper's arm these are the closed
forms above). The image-error bound of Proposition 5.1 (c) (``e_bound``) needs ``J``
invertible (``nu^ = J nu'``): with more image errors than joints (a pattern, or three links)
only the projection ``J J^+ nu^`` is bounded by ``nu'``, and ``e_bound`` is NaN.
"""

from __future__ import annotations
from jax import Array

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import pytree_dataclass
from ..control.paper import AdaptiveLaw
from ..errors import TheoryError
from ..model.camera import rotate_t
from ..model.features import project_points, reconstruct_mean
from ..sim.closed_loop import State, derive, filter_accels, object_position, rhs, sense_obstacle
from ..sim.scenario import Scenario
from ..sim.validation import is_concrete, validate_static
from .bounds import Bound as Bound
from .bounds import Constants as Constants
from .bounds import _cast, _gamma_ok
from .bounds import constants as constants
from .bounds import envelope as envelope
from .bounds import tightest as tightest
from .bounds import violations as violations




# --- checks -----------------------------------------------------------------------------------

def check_scenario(scenario: Scenario) -> Scenario:
    """Raise :class:`TheoryError` unless ``scenario`` is covered by Section 5: the paper's
    law (``controller`` a :class:`jaxvs.AdaptiveLaw`) in the continuous, ideal loop (static,
    always checked), and, for concrete values (leaves may carry batch axes), ``Gamma``
    symmetric positive definite and no image noise. Returns ``scenario``."""
    validate_static(scenario)
    law = scenario.controller
    if type(law) is not AdaptiveLaw:
        raise TheoryError(f"the Section 5 checks cover the paper's adaptive law: controller "
                          f"must be a jaxvs.AdaptiveLaw (eq. 15, 18), got controller "
                          f"{type(law).__name__}")
    if scenario.control_period or scenario.hardware:
        raise TheoryError("the Section 5 checks cover the continuous, ideal loop "
                          "(control_period=0, hardware=False)")
    if not is_concrete(scenario):
        return scenario
    G = np.asarray(law.Gamma, np.float64)
    p = scenario.plant.n_params
    if G.shape[-2:] != (p, p):
        raise TheoryError(f"controller.Gamma must have shape ({p}, {p}), got {G.shape}")
    if not np.all(np.isfinite(G)):
        raise TheoryError("controller.Gamma must be finite")
    asym = np.abs(G - np.swapaxes(G, -1, -2)).max()
    if asym > 1e-12 * max(np.abs(G).max(), 1e-300):
        raise TheoryError(f"controller.Gamma must be symmetric for V (eq. 22), got an "
                          f"asymmetry of {asym:g}")
    ev = np.linalg.eigvalsh(G).min()
    if not ev > 0:
        raise TheoryError(f"controller.Gamma must be positive definite (V holds Gamma^-1, "
                          f"eq. 22), got min eigenvalue {ev:g}; Gamma = 0 (no adaptation) is "
                          f"outside Section 5")
    if np.any(np.asarray(scenario.sensor.pixel_noise, np.float64) > 0):
        raise TheoryError("sensor.pixel_noise must be 0: the saved states do not carry the "
                          "image noise, and Section 5 is the noise-free loop")
    return scenario


# --- along the run ----------------------------------------------------------------------------

@pytree_dataclass
class Trace:
    """Section 5 quantities at the saved times of one run (leading axis T; NaN after a
    failure, ``valid`` False there).

    ``t`` (s); ``V``, ``V_nu = ½ nu'^T H nu'``, ``V_theta = ½ theta~^T Gamma^-1 theta~``;
    ``nu`` = nu' (T, n) rad/s; ``dqr`` qr', ``ddqr`` the controller's qr'', ``ddqr_true`` the
    true d/dt qr' (rad/s²), ``ddq`` q'' (T, n); ``H`` (T, n, n); ``KC_nu`` = (K + C) nu' and
    ``Y_theta`` = Y(q, q', qr'', qr') theta~ (T, n) N m; ``eps``, ``eps_paper``,
    ``eps_rotation`` (T, n) N m; ``eps_o = v_o - v_o^`` (T, 2) m/s; ``residual`` of eq. (21)
    with jvp ``nu''`` (T, n) N m; ``dV`` (jvp) and ``dV_eq24`` (eq. 24) (T,) W; ``e`` the
    true image error (T, 2) px (the RMS pair over a pattern's points); ``sigma_J =
    sigma_max(J)`` (T,) px/rad; ``valid`` (T,). ``n = 2`` for the paper's arm."""

    t: Array
    V: Array
    V_nu: Array
    V_theta: Array
    nu: Array
    dqr: Array
    ddqr: Array
    ddqr_true: Array
    ddq: Array
    H: Array
    KC_nu: Array
    Y_theta: Array
    eps: Array
    eps_paper: Array
    eps_rotation: Array
    eps_o: Array
    residual: Array
    dV: Array
    dV_eq24: Array
    e: Array
    sigma_J: Array
    valid: Array


def law_inputs(P, x: State, t):
    """What the law reads at the state ``x`` (component view) and time ``t``, noise-free (the
    stages of :func:`jaxvs.sim.closed_loop.rhs` up to the law, without the fusion points):
    ``(tr, xi, e, xi_o'', z'')`` with the true image ``xi`` and the error ``e`` as the arm's
    :meth:`~jaxvs.model.robot.ArmModel.reference` takes them (pairs; tuples of the pattern's
    pairs with a pattern)."""
    arm = P.arm
    tr = arm.trig(x.q)
    p = arm.tip(tr)
    s_o = object_position(P, t)
    _, f_img = sense_obstacle(P, tr, p)
    if P.n_points:
        xis = project_points(P.kc, tr, p, s_o, P.points, arm.project)
        s_meas = reconstruct_mean(P.kc_hat, tr, p, xis, P.points, arm.reconstruct)
        e = tuple((d[0] + x.xi_o[0] - xj[0], d[1] + x.xi_o[1] - xj[1])
                  for d, xj in zip(P.points_xi_d, xis))
        xi = xis
    else:
        xi = arm.project(P.kc, tr, p, s_o)
        s_meas = arm.reconstruct(P.kc_hat, tr, p, xi)
        e = tuple(P.xi_d[i] + x.xi_o[i] - xi[i] for i in range(2))
    ddz, ddxo = filter_accels(P, x, s_meas, f_img)
    return tr, xi, e, ddxo, ddz


def _reference(P, x: State, tr, xi, e, ddxo, ddz):
    """The law's ``(qr', qr'', det)`` (eq. 14–17; §10 with a pattern) at these inputs."""
    return P.arm.reference(P.law.Lambda, P.kc_hat, tr, x.q, x.dq, xi, e, x.dxi_o, ddxo, x.dz,
                           ddz, P.n_points > 0)


def reference_at(P, x: State, t):
    """The controller's ``(qr', qr'', xi)`` at the state ``x`` (component view) and time
    ``t``: :func:`law_inputs` and the arm's reference rates, noise-free (the same functions
    as :func:`jaxvs.sim.closed_loop.rhs`). ``xi`` is the image the law reads: a pair, or a
    tuple of the pattern's pairs."""
    tr, xi, e, ddxo, ddz = law_inputs(P, x, t)
    dqr, ddqr, _ = _reference(P, x, tr, xi, e, ddxo, ddz)
    return dqr, ddqr, xi


def _mv(A, v):
    return jnp.einsum("...ij,...j->...i", A, v)


def _mat(rows):
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*r), -1) for r in rows], -2)


def _point(P, mats, xv: State, t):
    """All Section 5 quantities at one saved state ``xv`` (vector view, unbatched), on the
    arm's model ``P.arm`` (module docstring)."""
    K, Lam, Ginv, GinvL = mats
    arm = P.arm
    x = xv.unstacked(P.law)
    dx, out = rhs(P, x, t)
    one = jnp.ones_like(t)

    def qr1(x, t):
        return jnp.stack(reference_at(P, x, t)[0])

    dqr, D = jax.jvp(qr1, (x, t), (dx, one))
    tr, xi, e, ddxo, ddz = law_inputs(P, x, t)
    ddqr = jnp.stack(_reference(P, x, tr, xi, e, ddxo, ddz)[1])
    dq, th_hat = xv.dq, xv.controller.theta_hat
    ddq = jnp.stack(dx.dq)
    theta = jnp.stack(P.theta)
    tt = theta - th_hat
    H = _mat(arm.inertia(P.theta, tr))
    C = _mat(arm.coriolis(P.theta, tr, x.dq))
    Y = _mat(arm.regressor(tr, x.dq, tuple(ddqr), tuple(dqr)))
    Ytt = Y @ tt
    nu = dqr - dq
    dnu = D - ddq
    eps = _mv(H, ddqr - D)
    KC_nu = _mv(K + C, nu)
    residual = _mv(H, dnu) + KC_nu - Ytt + eps

    # The paper's eps and the rotation term it drops, as jvps of the law's qr' (module
    # docstring): in the errors along w = J_o (v_o - v_o^), in the images along -w.
    v_o = jnp.stack(jax.jvp(lambda s: object_position(P, s), (t,), (one,))[1])
    eps_o = v_o - xv.dz
    c, s = arm.camera_angle(tr)
    w = rotate_t(c, s, P.kc_hat * eps_o[0], P.kc_hat * eps_o[1])
    xis, es = (xi, e) if P.n_points else ((xi,), (e,))

    def law(xis_, es_):
        xi_, e_ = (xis_, es_) if P.n_points else (xis_[0], es_[0])
        return jnp.stack(_reference(P, x, tr, xi_, e_, ddxo, ddz)[0])

    zero = tuple((jnp.zeros_like(w[0]), jnp.zeros_like(w[1])) for _ in xis)
    along = tuple((w[0], w[1]) for _ in xis)
    against = tuple((-w[0], -w[1]) for _ in xis)
    eps_paper = _mv(H, jax.jvp(law, (xis, es), (zero, along))[1])
    eps_rot = _mv(H, jax.jvp(law, (xis, es), (against, zero))[1])
    J = jnp.concatenate([_mat(arm.image_jacobian(P.kc_hat, tr, xj)) for xj in xis])
    sigma_J = jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(J.T @ J)[-1], 0.0))

    def lyap(x, t):
        n = jnp.stack(reference_at(P, x, t)[0]) - jnp.stack(x.dq)
        Hx = _mat(arm.inertia(P.theta, arm.trig(x.q)))
        dth = theta - jnp.stack(x.controller.theta_hat)
        return 0.5 * n @ (Hx @ n), 0.5 * dth @ (Ginv @ dth)

    (V_nu, V_th), (dVn, dVt) = jax.jvp(lyap, (x, t), (dx, one))
    dV_eq24 = -nu @ (K @ nu) - tt @ (GinvL @ tt) - nu @ eps + tt @ (GinvL @ theta)
    return dict(V=V_nu + V_th, V_nu=V_nu, V_theta=V_th, nu=nu, dqr=dqr, ddqr=ddqr,
                ddqr_true=D, ddq=ddq, H=H, KC_nu=KC_nu, Y_theta=Ytt, eps=eps,
                eps_paper=eps_paper, eps_rotation=eps_rot, eps_o=eps_o, residual=residual,
                dV=dVn + dVt, dV_eq24=dV_eq24, e=jnp.stack(out.e), sigma_J=sigma_J)


def trace(rollout, scenario: Scenario) -> Trace:
    """:class:`Trace` of one run: ``rollout`` from ``simulate(scenario, save_every=k)`` with
    ``k >= 1`` (vmappable over both)."""
    _check(rollout, scenario)
    return _trace_jit(rollout, _cast(scenario))  # cast first: one compilation per dtype


def _check(rollout, scenario):
    check_scenario(scenario)
    if np.shape(rollout.t)[-1:] == (0,):
        raise TheoryError("the rollout holds no trajectory: simulate with save_every >= 1")


def _trace(rollout, scenario: Scenario) -> Trace:
    sc = _cast(scenario)
    P = derive(sc)
    law = sc.controller
    ok = _gamma_ok(law.Gamma)
    G = jnp.where(ok, jnp.asarray(law.Gamma), jnp.eye(sc.plant.n_params,
                                                       dtype=jnp.dtype(sc.dtype)))
    Ginv = jnp.where(ok, jnp.linalg.inv(G), jnp.nan)
    mats = (jnp.asarray(law.K), jnp.asarray(law.Lambda), Ginv, Ginv @ jnp.asarray(law.L))
    dtype = jnp.dtype(sc.dtype)
    xs = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), rollout.states())
    t = jnp.asarray(rollout.t, dtype)
    d = jax.vmap(lambda xv, ti: _point(P, mats, xv, ti))(xs, t)
    valid = jnp.isfinite(t)
    for v in d.values():
        valid = valid & jnp.all(jnp.isfinite(v.reshape(v.shape[0], -1)), -1)
    return Trace(t=t, valid=valid, **d)


_trace_jit = jax.jit(_trace)


def fd_derivative(y, h):
    """Time derivative of the series ``y`` (T, ...) sampled every ``h`` s by the 5-point
    central difference (error ``h⁴/30 y^(5)``); the two samples at each end are NaN."""
    y = jnp.asarray(y)
    d = (y[:-4] - 8.0 * y[1:-3] + 8.0 * y[3:-1] - y[4:]) / (12.0 * h)
    pad = jnp.full((2, *y.shape[1:]), jnp.nan, y.dtype)
    return jnp.concatenate([pad, d, pad])


def identity_residual_fd(tr: Trace):
    """Residual of eq. (21) with ``nu''`` from :func:`fd_derivative` of ``nu'`` along the
    saved trajectory (uniform spacing), ``H nu''_fd + (K + C) nu' - Y theta~ + eps`` (T, 2)
    N m: zero up to the integration error of the run and the differencing error."""
    h = tr.t[1] - tr.t[0]
    return _mv(tr.H, fd_derivative(tr.nu, h)) + tr.KC_nu - tr.Y_theta + tr.eps


# --- summary ----------------------------------------------------------------------------------

@pytree_dataclass
class Summary:
    """Scalars of one run (NaN where undefined). Late window: ``t >= late_start``.

    Lyapunov function: ``V0``; ``V_late`` = max V, ``V_nu_late`` = max ½ nu'^T H nu' over the
    late window; ``envelope_late`` = max of the envelope there; ``ultimate`` = rho/gamma;
    ``frac_violated`` (fraction of the run's valid samples with V above its envelope) and
    ``violated``; ``frac_eq30_violated``: samples where ``V' > -gamma V + rho_inst`` (eq. 30
    pointwise, ``rho_inst`` with the instantaneous ``|eps|²``). The same for the envelope
    restarted at ``t_restart`` (``*_restart``). Joint rates: ``nu_late`` = max ``|nu'|`` and
    ``nu_bound`` = ``sqrt(2 env_late / lam_H)`` (``V >= ½ lam_H |nu'|²``). Image error:
    ``e_late`` = max ``|e|`` (px) and ``e_bound = (sup sigma_J nu_bound + kc^ sup |eps_o|) /
    lam_Lambda``, sups over the late window (from ``nu = e' + Lambda e = J nu' - J_o eps_o``
    (eq. 31): ``|e|`` is ultimately below ``sup |nu| / lambda_min(Lambda)``; ``J`` and
    ``eps_o`` are taken from the run, a posteriori).
    ``eps_sup`` = sup ``|eps|`` over the run, ``eps_late``, ``eps_paper_late`` = max
    over the late window, ``eps_gap_late`` = max ``|eps - eps_paper|`` / max ``|eps|`` there.
    ``residual_rel`` = max ``|eq. 21 residual|`` / max of the largest term; ``dV_rel`` = max
    ``|V' - eq. 24|`` / max ``|V'|``. ``delta, eta, gamma`` of the envelope from t = 0;
    ``failed``."""

    V0: Array
    V_late: Array
    V_nu_late: Array
    envelope_late: Array
    ultimate: Array
    frac_violated: Array
    violated: Array
    frac_eq30_violated: Array
    envelope_late_restart: Array
    ultimate_restart: Array
    frac_violated_restart: Array
    nu_late: Array
    nu_bound: Array
    nu_bound_restart: Array
    e_late: Array
    e_bound: Array
    e_bound_restart: Array
    eps_sup: Array
    eps_late: Array
    eps_paper_late: Array
    eps_gap_late: Array
    residual_rel: Array
    dV_rel: Array
    delta: Array
    eta: Array
    gamma: Array
    failed: Array


@pytree_dataclass
class Analysis:
    """:func:`analyze` of one run: the :class:`Trace`, the :class:`Constants`, the
    envelope ``bound`` (from ``t = 0``), the envelope restarted at ``t_restart``
    (``bound_restart``) and the :class:`Summary`."""

    trace: Trace
    constants: Constants
    bound: Bound
    bound_restart: Bound
    summary: Summary


def _norm(v):
    return jnp.sqrt(jnp.sum(v * v, -1))


def _wmax(x, mask):
    m = jnp.where(mask, x, -jnp.inf).max()
    return jnp.where(jnp.isfinite(m), m, jnp.nan)


def analyze(rollout, scenario: Scenario, *, late_start=None, t_restart=None,
            rtol=None) -> Analysis:
    """Section 5 along one run (vmappable over ``rollout`` and ``scenario``).

    ``late_start`` (s; default the last quarter of the saved times) starts the late window;
    ``t_restart`` (s; default ``scenario.transient``) restarts the second envelope, with its
    own ``delta, eta`` and ``sup |eps|`` over ``[t_restart, t]`` (the start-up transient of
    the velocity filter dominates ``sup |eps|``); ``rtol`` as in
    :func:`violations`. Jitted (one compilation per trajectory length and options)."""
    _check(rollout, scenario)
    return _analyze_jit(rollout, _cast(scenario), late_start, t_restart, rtol)


def _analyze(rollout, scenario, late_start, t_restart, rtol) -> Analysis:
    tr = _trace(rollout, scenario)
    c = constants(scenario)
    t, valid = tr.t, tr.valid
    late_start = 0.75 * t[-1] if late_start is None else late_start
    t_restart = scenario.transient if t_restart is None else t_restart
    eps_sq = jnp.sum(tr.eps ** 2, -1)
    b = envelope(t, tr.V, eps_sq, c, valid=valid)
    br = envelope(t, tr.V, eps_sq, c, valid=valid, t0=t_restart)
    late = valid & (t >= late_start)
    fv, anyv = violations(tr.V, b.envelope, valid=valid, rtol=rtol)
    fvr, _ = violations(tr.V, br.envelope, valid=valid & (t >= br.t0), rtol=rtol)
    rho_inst = 0.5 * c.gamma_L * b.delta ** 2 * c.theta_sq + 0.5 * b.eta ** 2 * eps_sq
    f30, _ = violations(tr.dV, -b.gamma * tr.V + rho_inst,
                        valid=valid & b.bounded, rtol=rtol)
    env_late, env_late_r = _wmax(b.envelope, late), _wmax(br.envelope, late)
    nu_b, nu_br = jnp.sqrt(2.0 * env_late / c.lam_H), jnp.sqrt(2.0 * env_late_r / c.lam_H)
    eps_o_late = _wmax(_norm(tr.eps_o), late)
    sJ = _wmax(tr.sigma_J, late)
    kc_hat = jnp.asarray(scenario.camera_model.kc, t.dtype)
    e_b, e_br = ((sJ * n + kc_hat * eps_o_late) / c.lam_Lambda for n in (nu_b, nu_br))
    if _overdetermined(scenario):  # Proposition 5.1 (c) needs J invertible (docstring)
        e_b = e_br = jnp.full_like(e_b, jnp.nan)
    eps_n, epsp_n = _norm(tr.eps), _norm(tr.eps_paper)
    eps_late = _wmax(eps_n, late)
    terms = jnp.stack([_norm(_mv(tr.H, tr.ddqr_true - tr.ddq)), _norm(tr.KC_nu),
                       _norm(tr.Y_theta), eps_n])
    scale = _wmax(terms.max(0), valid)
    s = Summary(
        V0=tr.V[0], V_late=_wmax(tr.V, late), V_nu_late=_wmax(tr.V_nu, late),
        envelope_late=env_late, ultimate=b.ultimate, frac_violated=fv, violated=anyv,
        frac_eq30_violated=f30, envelope_late_restart=env_late_r,
        ultimate_restart=br.ultimate, frac_violated_restart=fvr,
        nu_late=_wmax(_norm(tr.nu), late), nu_bound=nu_b, nu_bound_restart=nu_br,
        e_late=_wmax(_norm(tr.e), late), e_bound=e_b, e_bound_restart=e_br,
        eps_sup=jnp.sqrt(_wmax(eps_sq, valid)), eps_late=eps_late,
        eps_paper_late=_wmax(epsp_n, late),
        eps_gap_late=_wmax(_norm(tr.eps - tr.eps_paper), late) / eps_late,
        residual_rel=_wmax(_norm(tr.residual), valid) / scale,
        dV_rel=_wmax(jnp.abs(tr.dV - tr.dV_eq24), valid) / _wmax(jnp.abs(tr.dV), valid),
        delta=b.delta, eta=b.eta, gamma=b.gamma, failed=~valid.all())
    return Analysis(trace=tr, constants=c, bound=b, bound_restart=br, summary=s)


def _overdetermined(sc):
    """More image errors than joints (a pattern, or three links): ``J`` is not square."""
    m = 1 if sc.pattern is None else sc.pattern.m
    return 2 * m != sc.plant.n


_analyze_jit = jax.jit(_analyze)


def analyze_batch(rollouts, scenarios: Scenario, *, late_start=None, t_restart=None,
                  rtol=None) -> Analysis:
    """:func:`analyze` over a batch (a leading axis on every leaf of both; one compiled
    ``jit(vmap)``), after checking the concrete scenarios (:func:`check_scenario`)."""
    _check(rollouts, scenarios)
    return _analyze_batch(rollouts, _cast(scenarios), late_start, t_restart, rtol)


@jax.jit
def _analyze_batch(rollouts, scenarios, late_start, t_restart, rtol):
    return jax.vmap(lambda r, s: _analyze(r, s, late_start, t_restart, rtol))(rollouts,
                                                                             scenarios)
