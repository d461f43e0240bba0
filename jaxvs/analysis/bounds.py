"""The bound of the paper's Section 5 (eq. 26–30, docs/model.md §9, §13): its constants, the
tightest choice of ``delta, eta`` and the comparison-lemma envelope, for
:mod:`jaxvs.analysis.theory`.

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
"""

from __future__ import annotations
from jax import Array

import jax
import jax.numpy as jnp
from jax import lax

from .._pytree import pytree_dataclass
from ..sim.closed_loop import derive
from ..sim.scenario import Scenario
from ..sim.validation import _definite
from .inertia import extremes


def _gamma_ok(Gamma):
    """Traced check: ``Gamma`` symmetric positive definite (NaN results otherwise)."""
    G = jnp.asarray(Gamma)
    sym = jnp.all(jnp.abs(G - G.T) <= 1e-12 * jnp.maximum(jnp.abs(G).max(), 1e-300))
    return sym & _definite(G, strict=True)


def _cast(sc: Scenario) -> Scenario:
    dtype = jnp.dtype(sc.dtype)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), sc)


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
