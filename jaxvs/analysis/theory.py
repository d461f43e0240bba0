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

Constants (eq. 26–30, as docs/model.md §13 writes them): ``mu_K = sigma_min(K)``, ``mu =
sigma_min(Gamma^-1 L)``, ``gamma_L = sigma_max(Gamma^-1 L)``, ``beta_1 = ½ sup_q
sigma_max(H)`` and ``lam_H = inf_q lambda_min(H)`` (:func:`jaxvs.analysis.inertia.extremes`:
a grid over the relative angles refined by a pattern search; for the paper's arm ``H`` is
affine in ``cos q2``, so the extremes lie at ``q2 = 0`` or ``pi``, grid points, and the
search equals the closed form :func:`jaxvs.analysis.inertia.two_link_extremes` to rounding),
``beta_2 = ½ sigma_max(Gamma^-1)``,
``alpha_1 = mu_K - 1/(2 eta²)``, ``alpha_2 = mu - gamma_L/(2 delta²)``, ``gamma =
min(alpha_1/beta_1, alpha_2/beta_2)``, ``rho(t) = gamma_L delta²/2 |theta|² + eta²/2
sup_{s<=t} |eps(s)|²``; envelope ``V(0) e^{-gamma t} + rho(t)/gamma (1 - e^{-gamma t})``
and ultimate bound ``rho/gamma``.

**Choice of delta, eta** (:func:`tightest`): for a target ``gamma = g`` the smallest
``delta², eta²`` that keep ``alpha_1 >= g beta_1`` and ``alpha_2 >= g beta_2`` are
``delta² = gamma_L / (2 (mu - g beta_2))`` and ``eta² = 1 / (2 (mu_K - g beta_1))``; since
``rho`` grows with both, the tightest ultimate bound is ``min_g N(g)/g`` with ``N(g) = rho``
at those values, over ``0 < g < min(mu/beta_2, mu_K/beta_1)``. Each term of ``N(g)/g`` is
``c / (g (m - b g))``, the reciprocal of a positive concave function, so ``N(g)/g`` is convex
and its minimiser is the one root of ``g N'(g) - N(g)``, found by bisection (exact to
rounding; both alphas positive by construction). ``delta, eta`` are chosen per run for the
``sup |eps|²`` of the whole window (the bound holds for any fixed choice, so choosing after
the fact is legitimate).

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
from jax import lax

from .._pytree import pytree_dataclass
from ..control.paper import AdaptiveLaw
from ..errors import TheoryError
from ..model.camera import rotate_t
from ..model.features import project_points, reconstruct_mean
from ..sim.closed_loop import State, derive, filter_accels, object_position, rhs, sense_obstacle
from ..sim.scenario import Scenario
from ..sim.validation import _definite, is_concrete, validate_static
from .inertia import extremes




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


def _gamma_ok(Gamma):
    """Traced check: ``Gamma`` symmetric positive definite (NaN results otherwise)."""
    G = jnp.asarray(Gamma)
    sym = jnp.all(jnp.abs(G - G.T) <= 1e-12 * jnp.maximum(jnp.abs(G).max(), 1e-300))
    return sym & _definite(G, strict=True)


def _cast(sc: Scenario) -> Scenario:
    dtype = jnp.dtype(sc.dtype)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), sc)


# --- constants of eq. 26-30 -------------------------------------------------------------------

@pytree_dataclass
class Constants:
    """The constants of eq. (26)–(29) that do not depend on ``delta, eta`` (one run).

    ``mu_K = sigma_min(K)``, ``mu = sigma_min(Gamma^-1 L)``, ``gamma_L = sigma_max(Gamma^-1
    L)``, ``beta_1 = ½ sup_q sigma_max(H)`` (kg m²), ``beta_2 = ½ sigma_max(Gamma^-1)``,
    ``theta_sq = |theta|²`` (true parameters); for the image-error bound ``lam_H = inf_q
    lambda_min(H)`` and ``lam_Lambda = lambda_min(sym Lambda)``; ``ok``: ``Gamma`` symmetric
    positive definite.

    The steps ``nu'^T K nu' >= mu_K |nu'|²`` and ``theta~^T Gamma^-1 L theta~ >= mu
    |theta~|²`` of eq. (26) need ``K`` and ``Gamma^-1 L`` symmetric (diagonal gains, or
    ``Gamma`` and ``L`` commuting); otherwise the smallest eigenvalue of the symmetric part,
    which may be below the smallest singular value, is the valid constant. The specification's
    singular values are kept; :attr:`Summary.frac_eq30_violated` checks eq. (30) pointwise."""

    mu_K: Array
    mu: Array
    gamma_L: Array
    beta_1: Array
    beta_2: Array
    theta_sq: Array
    lam_H: Array
    lam_Lambda: Array
    ok: Array


def constants(scenario: Scenario) -> Constants:
    """:class:`Constants` of one (unbatched or vmapped) scenario, in its dtype."""
    sc = _cast(scenario)
    law = sc.controller
    K, Lam, G, L = (jnp.asarray(a) for a in (law.K, law.Lambda, law.Gamma, law.L))
    ok = _gamma_ok(G)
    Ginv = jnp.linalg.inv(jnp.where(ok, G, jnp.eye(G.shape[-1], dtype=G.dtype)))
    sv = lambda A: jnp.linalg.svd(A, compute_uv=False)  # noqa: E731 (descending)
    sK, sGL, sGi = sv(K), sv(Ginv @ L), sv(Ginv)
    th = derive(sc).theta
    ext = extremes(sc.plant.model(), jnp.stack(th))  # H's extremes over q (docstring)
    nan = jnp.asarray(jnp.nan, G.dtype)
    m = lambda v: jnp.where(ok, v, nan)  # noqa: E731
    return Constants(mu_K=sK[-1], mu=m(sGL[-1]), gamma_L=m(sGL[0]), beta_1=0.5 * ext.lam_max,
                     beta_2=m(0.5 * sGi[0]), theta_sq=sum(a * a for a in th),
                     lam_H=ext.lam_min,
                     lam_Lambda=jnp.linalg.eigvalsh(0.5 * (Lam + Lam.T))[0], ok=ok)


def tightest(c: Constants, eps_sup_sq, iters: int = 200):
    """``(delta, eta)`` minimising the ultimate bound ``rho / gamma`` for a given
    ``sup |eps|²`` (module docstring: a convex problem in ``gamma``, solved by bisection on
    the root of ``g N'(g) - N(g)``). NaN where the argument has no bound (``mu = 0``)."""
    a_th = 0.5 * c.gamma_L * c.theta_sq           # rho = a_th delta² + a_eps eta²
    a_eps = 0.5 * eps_sup_sq
    gmax = jnp.minimum(c.mu / c.beta_2, c.mu_K / c.beta_1)

    def d2(g):
        return c.gamma_L / (2.0 * (c.mu - g * c.beta_2))

    def e2(g):
        return 1.0 / (2.0 * (c.mu_K - g * c.beta_1))

    def slope_sign(g):  # g N'(g) - N(g), N(g) = a_th d2(g) + a_eps e2(g)
        dn = a_th * 2.0 * c.beta_2 * d2(g) ** 2 / c.gamma_L + a_eps * 2.0 * c.beta_1 * e2(g) ** 2
        return g * dn - (a_th * d2(g) + a_eps * e2(g))

    def body(_, lohi):
        lo, hi = lohi
        u = 0.5 * (lo + hi)
        pos = slope_sign(u * gmax) > 0
        return jnp.where(pos, lo, u), jnp.where(pos, u, hi)

    zero = jnp.zeros_like(gmax)
    lo, hi = lax.fori_loop(0, iters, body, (zero, zero + 1.0))
    g = 0.5 * (lo + hi) * gmax
    bounded = c.ok & (c.mu > 0) & (gmax > 0)
    nan = jnp.asarray(jnp.nan, g.dtype)
    return (jnp.where(bounded, jnp.sqrt(d2(g)), nan), jnp.where(bounded, jnp.sqrt(e2(g)), nan))


@pytree_dataclass
class Bound:
    """The bound of eq. (30) over a window ``t >= t0`` of one run.

    ``delta, eta`` (chosen by :func:`tightest` unless given), ``alpha_1, alpha_2, gamma``
    (1/s), ``rho`` (T,) ``= gamma_L delta²/2 |theta|² + eta²/2 sup_{t0<=s<=t} |eps(s)|²``,
    ``envelope`` (T,) ``V(t0) e^{-gamma (t-t0)} + rho(t)/gamma (1 - e^{-gamma (t-t0)})``
    (``+inf`` before ``t0``, after the last valid sample, or without a bound), ``ultimate``
    ``rho(T)/gamma``, ``bounded`` (``mu > 0``, ``Gamma`` valid), ``t0``."""

    t0: Array
    delta: Array
    eta: Array
    alpha_1: Array
    alpha_2: Array
    gamma: Array
    rho: Array
    envelope: Array
    ultimate: Array
    bounded: Array


def envelope(t, V, eps_sq, c: Constants, *, valid=None, t0=0.0, delta=None, eta=None) -> Bound:
    """The comparison-lemma envelope of eq. (30) on the series ``V`` (T,) and ``|eps|²``
    (T,) at times ``t`` (T,), restarted at ``t0`` (s; the first sample with ``t >= t0``
    gives ``V(t0)``). ``valid`` (T,) masks samples out (a failed run's NaN tail); ``delta``
    and ``eta`` default to the tightest choice for the window's ``sup |eps|²``."""
    t, V, eps_sq = jnp.asarray(t), jnp.asarray(V), jnp.asarray(eps_sq)
    valid = jnp.isfinite(V) & jnp.isfinite(eps_sq) if valid is None else jnp.asarray(valid)
    win = valid & (t >= t0)
    i0 = jnp.argmax(t >= t0)
    t_start, V0 = t[i0], V[i0]
    sup = lax.cummax(jnp.where(win, eps_sq, 0.0))
    if delta is None or eta is None:
        d, h = tightest(c, sup[-1])
        delta = d if delta is None else jnp.asarray(delta, t.dtype)
        eta = h if eta is None else jnp.asarray(eta, t.dtype)
    a1 = c.mu_K - 1.0 / (2.0 * eta ** 2)
    a2 = c.mu - c.gamma_L / (2.0 * delta ** 2)
    gam = jnp.minimum(a1 / c.beta_1, a2 / c.beta_2)
    bounded = c.ok & (c.mu > 0) & (a1 > 0) & (a2 > 0)
    rho = 0.5 * c.gamma_L * delta ** 2 * c.theta_sq + 0.5 * eta ** 2 * sup
    s = jnp.maximum(t - t_start, 0.0)
    env = V0 * jnp.exp(-gam * s) - rho * jnp.expm1(-gam * s) / gam
    inf = jnp.asarray(jnp.inf, t.dtype)
    alive = jnp.cumprod(jnp.where(t >= t0, valid, True).astype(t.dtype)) > 0
    env = jnp.where(win & alive & bounded & valid[i0], env, inf)
    return Bound(t0=t_start, delta=delta, eta=eta, alpha_1=a1, alpha_2=a2, gamma=gam,
                 rho=rho, envelope=env, ultimate=jnp.where(bounded, rho[-1] / gam, inf),
                 bounded=bounded)


def violations(V, env, *, valid=None, rtol=None):
    """``(fraction of valid samples with V > env (1 + rtol), any)``; samples where ``env``
    is ``+inf`` (no claim) never count as violations but do count in the fraction's
    denominator. ``rtol`` defaults to ``1e4`` machine epsilons of the dtype (rounding of
    the envelope's own arithmetic; 2e-12 in float64)."""
    V, env = jnp.asarray(V), jnp.asarray(env)
    if rtol is None:
        rtol = 1e4 * jnp.finfo(V.dtype).eps
    valid = jnp.isfinite(V) if valid is None else jnp.asarray(valid)
    bad = valid & (V > env * (1.0 + rtol))
    n = jnp.maximum(valid.sum(), 1)
    return bad.sum() / n, bad.any()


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
