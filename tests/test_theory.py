"""Section 5 checks (jaxvs.analysis.theory, docs/model.md §13): the closed-loop identity of eq.
(21), the exact
eps against a finite difference, the constants and envelope of eq. (26)–(30), vmapping."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.analysis import inertia, theory
from jaxvs.model import baselines
from jaxvs.studies.uncertainty import UncertaintyModel, Uniform

ROOT = Path(__file__).resolve().parents[1]

# The paper scenario before the first obstacle approach (the refractory force is off until
# about 4 s, so the vector field is smooth on the window), float64, RK4.
HORIZON = 3.5


def _run(dt):
    sc = jaxvs.paper_scenario(dtype="float64", dt=dt, duration=HORIZON)
    r = jaxvs.simulate(sc, save_every=1)
    return sc, r, theory.analyze(r, sc).trace


@pytest.fixture(scope="module")
def runs():
    """The same run at dt = 1 ms and 2 ms, every step saved."""
    return {dt: _run(dt) for dt in (1e-3, 2e-3)}


def _window(tr, t0=0.2):
    t = np.asarray(tr.t)
    return (t >= t0) & np.isfinite(t)


def _max_norm(v, mask):
    return float(np.linalg.norm(np.asarray(v)[mask], axis=-1).max())


@pytest.mark.slow
def test_identity_eq21_exact(runs):
    """With the true derivatives (jvp of qr' along the true state derivative from rhs), eq. (21)
    is an identity of the closed loop: the residual H nu'' + (K + C) nu' - Y theta~ + eps is
    rounding only. Measured: 2e-13 N m against terms up to 670 N m; tolerance 1e-11 relative
    to the largest term. The rebuilt control chain gives rhs's torque."""
    sc, r, tr = runs[1e-3]
    scale = max(_max_norm(tr.KC_nu, slice(None)), _max_norm(tr.Y_theta, slice(None)))
    assert np.all(np.asarray(tr.valid))
    assert _max_norm(tr.residual, slice(None)) < 1e-11 * scale
    # V' by jvp equals eq. (24) (Property 3.1 and the adaptation law).
    dV, dV24 = np.asarray(tr.dV), np.asarray(tr.dV_eq24)
    assert np.abs(dV - dV24).max() < 1e-11 * np.abs(dV).max()
    # The chain rebuilt in theory.reference_at is the controller of closed_loop.rhs.
    P = jaxvs.sim.closed_loop.derive(sc)
    for i in (0, 1234, 3000):
        xv = jax.tree_util.tree_map(lambda a: a[i], r.states())
        x = xv.unstacked(P.law)
        dqr, ddqr, _ = theory.reference_at(P, x, r.t[i])
        tau, _, _ = P.arm.adaptive_torque(P.law.K, P.arm.trig(x.q), x.dq, dqr, ddqr,
                                          x.controller.theta_hat)
        tau_rhs = jaxvs.sim.closed_loop.rhs(P, x, r.t[i])[1].tau
        np.testing.assert_allclose(np.array(tau), np.array(tau_rhs), rtol=1e-12, atol=1e-10)


@pytest.mark.slow
def test_identity_eq21_along_the_saved_run(runs):
    """Eq. (21) with nu'' from a 5-point central difference of nu' along the saved run.

    The residual is then H (nu''_fd - nu''): the differencing error (h⁴/30 nu'^(5), h = dt)
    plus the derivative of RK4's global error (O(dt⁴), smooth in t), so it must fall like
    dt⁴. Measured max |residual| on t in [0.2, 3.3] s (after the fast start-up modes, filter
    poles at -200, K/lambda_min(H) ~ 500 1/s): 4.9e-4 N m at dt = 2 ms, 2.6e-5 at 1 ms,
    1.5e-6 at 0.5 ms (ratios 18.8 and 17.4, against 16 for dt⁴; sweeps/theory_check.py
    repeats this). Tolerance: 1e-4 N m at 1 ms (C dt⁴ with C = 1e8 N m/s⁴, 3.8 times the
    measured constant) and a ratio > 10 between 2 and 1 ms.
    """
    res = {}
    for dt, (_, _, tr) in runs.items():
        m = _window(tr) & (np.asarray(tr.t) <= HORIZON - 0.2)
        res[dt] = _max_norm(theory.identity_residual_fd(tr), m)
    assert res[1e-3] < 1e8 * 1e-3 ** 4
    assert res[2e-3] / res[1e-3] > 10.0


@pytest.mark.slow
def test_the_fd_residual_falls_like_dt4_only_after_the_start_up(runs):
    """The Section 5 guide's condition on the finite-difference check: over the whole run the max
    residual sits in the first milliseconds and falls slower than dt⁴ (measured order 2.7
    from 2 to 1 ms), from t = 10 ms on like dt⁴ (4.2). Thresholds: below 3.3 and above 3.8."""
    res = {}
    for dt, (_, _, tr) in runs.items():
        t = np.asarray(tr.t)
        r = np.linalg.norm(np.asarray(theory.identity_residual_fd(tr)), axis=-1)
        end = np.isfinite(r) & (t <= HORIZON - 0.2)
        res[dt] = (r[end].max(), float(t[end][np.argmax(r[end])]), r[end & (t >= 0.01)].max())
    whole = np.log2(res[2e-3][0] / res[1e-3][0])
    late = np.log2(res[2e-3][2] / res[1e-3][2])
    assert whole < 3.3 and late > 3.8, (whole, late)
    assert res[1e-3][1] < 0.005  # the whole run's maximum: in the start-up
    readme = (ROOT / "docs" / "guides" / "theory.md").read_text()
    claim = readme[readme.index("with finite differences along the saved run"):][:400]
    assert "start-up" in claim and "whole run" in claim


@pytest.mark.slow
def test_the_error_on_the_nominal_plant_rises_from_lambda_15_to_30():
    """The Section 5 guide's Remark 2 line: the late max |e| on the nominal plant (20 s, float64,
    the
    theory check's settings) is 2.27 px at Lambda = 15 and 2.37 px at 30 (measured), so "the
    error falls with Lambda" holds for the median over plants from 7.5 to 15 only; the
    guide gives the numbers."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=20.0)
    e = {}
    for lam in (15.0, 30.0):
        s = sc.replace(controller=sc.controller.replace(Lambda=lam * np.eye(2)))
        e[lam] = float(theory.analyze(jaxvs.simulate(s, save_every=10), s).summary.e_late)
    np.testing.assert_allclose([e[15.0], e[30.0]], [2.270, 2.373], atol=5e-3)
    readme = (ROOT / "docs" / "guides" / "theory.md").read_text()
    assert "on the nominal plant 3.68,\n  2.27 and 2.37 px" in readme
    assert "the measured error falls with Λ" not in readme


@pytest.mark.slow
def test_eps_against_finite_difference(runs):
    """eps = H (qr'' - d/dt qr') with d/dt qr' from jvp, against the 5-point central difference
    of qr' along the saved trajectory. Same error budget as the identity: measured max
    |eps_fd - eps| on t in [0.05, 3.3] s: 1.4e-3 N m at 2 ms, 7.7e-5 at 1 ms, 4.5e-6 at
    0.5 ms (dt⁴: ratios 18, 17). Tolerance 4e-4 N m at 1 ms (5 times the measured value,
    against eps up to 5.9 N m) and a ratio > 10. With the exact camera the gap to the paper's
    eps is the rotation term."""
    err = {}
    for dt, (_, _, tr) in runs.items():
        m = _window(tr, 0.05) & (np.asarray(tr.t) <= HORIZON - 0.2)
        D_fd = theory.fd_derivative(tr.dqr, dt)
        eps_fd = jnp.einsum("tij,tj->ti", tr.H, tr.ddqr - D_fd)
        err[dt] = _max_norm(eps_fd - tr.eps, m)
    assert err[1e-3] < 4e-4
    assert err[2e-3] / err[1e-3] > 10.0
    tr = runs[1e-3][2]
    gap = np.asarray(tr.eps - tr.eps_paper - tr.eps_rotation)
    assert np.abs(gap).max() < 1e-10 * np.abs(np.asarray(tr.eps)).max()
    # The dropped term is not negligible: a few per cent of eps once tracking.
    late = np.asarray(tr.t) > 2.0
    ratio = (np.linalg.norm(np.asarray(tr.eps_rotation)[late], axis=-1).max()
             / np.linalg.norm(np.asarray(tr.eps)[late], axis=-1).max())
    assert 0.005 < ratio < 0.5


def _diag_scenario():
    law = jaxvs.AdaptiveLaw(K=np.diag([50.0, 80.0]), Lambda=np.diag([10.0, 20.0]),
                            Gamma=np.diag([0.5, 1.0, 2.0, 1.0, 1.0, 4.0, 1.0]),
                            L=np.diag([1e-3, 2e-3, 2e-3, 1e-3, 4e-3, 4e-3, 1e-3]))
    return jaxvs.paper_scenario(controller=law, dtype="float64")


@pytest.mark.slow
def test_constants_diagonal_gains():
    """Hand-computed eq. (26)–(29) constants for diagonal gains, and beta_1 against a fine grid
    over q2 and the closed form (the sup at q2 = 0 or pi, which the arm-generic search finds
    to rounding)."""
    sc = _diag_scenario()
    c = theory.constants(sc)
    gl = np.array([2e-3, 2e-3, 1e-3, 1e-3, 4e-3, 1e-3, 1e-3])  # diag(Gamma^-1 L)
    assert float(c.mu_K) == pytest.approx(50.0)
    assert float(c.mu) == pytest.approx(gl.min())
    assert float(c.gamma_L) == pytest.approx(gl.max())
    assert float(c.beta_2) == pytest.approx(0.5 * 2.0)
    assert float(c.lam_Lambda) == pytest.approx(10.0)
    theta = np.asarray(jaxvs.theta_from_plant(sc.plant))
    assert float(c.theta_sq) == pytest.approx(theta @ theta)
    q2 = np.linspace(-np.pi, np.pi, 20001)
    H = jaxvs.model.dynamics.inertia(sc.plant, np.stack([0 * q2, q2], -1))
    ev = np.linalg.eigvalsh(np.asarray(H))
    assert float(c.beta_1) == pytest.approx(0.5 * ev[:, 1].max(), rel=1e-12)
    assert float(c.lam_H) == pytest.approx(ev[:, 0].min(), rel=1e-12)
    hmax, hmin = inertia.two_link_extremes(sc.plant.theta_terms(), sc.plant.l1)
    assert float(c.beta_1) == pytest.approx(0.5 * float(hmax), rel=1e-14)
    assert float(c.lam_H) == pytest.approx(float(hmin), rel=1e-14)
    # Hand values for the nominal plant: H(q2 = 0) = [[3.075, 0.499], [0.499, 0.289]].
    h11 = 0.19792 + 1.27 + 0.45 ** 2 * 4.44 + 2 * 0.45 * 0.4662 + 0.04895 + 0.24
    h12, h22 = 0.04895 + 0.24 + 0.45 * 0.4662, 0.04895 + 0.24
    lmax = 0.5 * (h11 + h22) + np.hypot(0.5 * (h11 - h22), h12)
    assert float(c.beta_1) == pytest.approx(0.5 * lmax, rel=1e-4)


@pytest.mark.slow
def test_tightest_delta_eta_against_grid():
    """The bisection minimum of rho/gamma over (delta, eta) against a dense log grid: no grid
    point is lower, and the best grid point is within the grid's resolution."""
    c = theory.constants(_diag_scenario())
    for E2 in (0.0, 0.04, 30.0):
        d, e = theory.tightest(c, E2)
        t = jnp.linspace(0.0, 1.0, 3)
        b = theory.envelope(t, jnp.ones(3), jnp.full(3, E2), c, delta=d, eta=e)
        assert bool(b.bounded)
        assert float(b.alpha_1) > 0 and float(b.alpha_2) > 0
        # both constraints tight at the optimum: gamma = alpha_1/beta_1 = alpha_2/beta_2
        assert float(b.alpha_1 / c.beta_1) == pytest.approx(float(b.alpha_2 / c.beta_2),
                                                             rel=1e-9)
        D, Eg = np.meshgrid(np.geomspace(0.3, 30, 801), np.geomspace(1e-2, 10, 801))
        a1 = float(c.mu_K) - 1 / (2 * Eg ** 2)
        a2 = float(c.mu) - float(c.gamma_L) / (2 * D ** 2)
        gam = np.minimum(a1 / float(c.beta_1), a2 / float(c.beta_2))
        rho = 0.5 * float(c.gamma_L) * D ** 2 * float(c.theta_sq) + 0.5 * Eg ** 2 * E2
        R = np.where((a1 > 0) & (a2 > 0), rho / gam, np.inf)
        assert R.min() >= float(b.ultimate) * (1 - 1e-9)
        assert R.min() <= float(b.ultimate) * (1 + 1e-2)   # grid steps of 0.9 %


@pytest.mark.slow
def test_envelope_known_answer_and_violation():
    """The envelope on a synthetic series with given delta, eta against the hand formula; a
    series that rises above it is reported violated, one just below is not; the running sup
    of |eps|² enters rho; a restart at t0 uses V(t0); L = 0 has no bound."""
    c = theory.constants(_diag_scenario())
    t = jnp.linspace(0.0, 10.0, 101)
    eps_sq = jnp.where(t < 3.0, 4.0, 0.25)          # sup stays 4 after t = 3
    V0, d, e = 2.0, 3.0, 0.5
    b = theory.envelope(t, jnp.full(101, V0), eps_sq, c, delta=d, eta=e)
    mu, gl, th2 = float(c.mu), float(c.gamma_L), float(c.theta_sq)
    a1, a2 = 50.0 - 1 / (2 * e ** 2), mu - gl / (2 * d ** 2)
    gam = min(a1 / float(c.beta_1), a2 / float(c.beta_2))
    rho = gl * d ** 2 / 2 * th2 + e ** 2 / 2 * 4.0
    env = V0 * np.exp(-gam * np.asarray(t)) + rho / gam * (1 - np.exp(-gam * np.asarray(t)))
    assert float(b.gamma) == pytest.approx(gam, rel=1e-12)
    np.testing.assert_allclose(np.asarray(b.rho), rho, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(b.envelope), env, rtol=1e-12)
    assert float(b.ultimate) == pytest.approx(rho / gam, rel=1e-12)
    below = jnp.asarray(env * (1 - 1e-9))
    assert theory.violations(below, b.envelope)[0] == 0.0
    above = below.at[60:70].set(jnp.asarray(env[60:70] * 1.01))
    frac, anyv = theory.violations(above, b.envelope)
    assert bool(anyv) and float(frac) == pytest.approx(10 / 101)
    # restart at t0 = 5 s: V(t0) from the series, eps sup over [5, t] only
    V = jnp.asarray(3.0 - 0.1 * np.asarray(t))
    br = theory.envelope(t, V, eps_sq, c, t0=5.0, delta=d, eta=e)
    i = int(np.searchsorted(np.asarray(t), 5.0))
    assert np.all(np.isinf(np.asarray(br.envelope)[:i]))
    rho_r = gl * d ** 2 / 2 * th2 + e ** 2 / 2 * 0.25
    s = np.asarray(t)[i:] - 5.0
    want = float(V[i]) * np.exp(-gam * s) + rho_r / gam * (1 - np.exp(-gam * s))
    np.testing.assert_allclose(np.asarray(br.envelope)[i:], want, rtol=1e-12)
    # no sigma-modification: outside the argument
    c0 = theory.constants(_diag_scenario().replace(
        controller=_diag_scenario().controller.replace(L=np.zeros((7, 7)))))
    b0 = theory.envelope(t, jnp.full(101, V0), eps_sq, c0)
    assert not bool(b0.bounded) and np.isinf(float(b0.ultimate))
    assert np.all(np.isinf(np.asarray(b0.envelope)))


@pytest.mark.slow
def test_refused_scenarios(runs):
    sc, r, _ = runs[1e-3]
    law = sc.controller
    with pytest.raises(theory.TheoryError, match="controller must be a jaxvs.AdaptiveLaw.*IBVS"):
        theory.trace(r, baselines.ibvs(sc))

    class Composite(jaxvs.AdaptiveLaw):  # a subclass may change the law: refused too
        pass

    with pytest.raises(theory.TheoryError, match="controller .*got controller Composite"):
        theory.trace(r, sc.replace(controller=Composite()))
    for G in (np.zeros((7, 7)), np.diag([1.0] * 6 + [-1.0])):
        with pytest.raises(theory.TheoryError, match="controller.Gamma must be positive definite"):
            theory.trace(r, sc.replace(controller=law.replace(Gamma=G)))
    A = np.eye(7)
    A[0, 1] = 0.1
    with pytest.raises(theory.TheoryError, match="controller.Gamma must be symmetric"):
        theory.analyze(r, sc.replace(controller=law.replace(Gamma=A)))
    with pytest.raises(theory.TheoryError, match="pixel_noise"):
        theory.analyze_batch(r, sc.replace(sensor=jaxvs.Sensor(pixel_noise=0.5)))
    with pytest.raises(theory.TheoryError, match="save_every"):
        theory.trace(r.replace(t=r.t[:0]), sc)
    assert issubclass(theory.TheoryError, jaxvs.JaxvsError)
    # Under tracing the values cannot raise: an invalid Gamma gives NaN.
    c = jax.jit(theory.constants)(sc.replace(controller=law.replace(Gamma=np.zeros((7, 7)))))
    assert not bool(c.ok) and np.isnan(float(c.mu))


@pytest.mark.slow
def test_vmap_equals_one_at_a_time(runs):
    """analyze_batch (jit of vmap) over 3 sampled plants equals analyze of each run (the runs
    of the module's 1 ms configuration, so that no new simulation is compiled)."""
    base = runs[1e-3][0]
    model = UncertaintyModel({"plant.m2": Uniform(20), "plant.payload": Uniform(low=0.0,
                                                                               high=1.0)})
    batch = model.sample(base, 3, np.arange(3))
    scs = [jax.tree_util.tree_map(lambda a: a[i], batch) for i in range(3)]
    one = [jaxvs.simulate(s, save_every=1) for s in scs]
    rs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *one)
    ab = theory.analyze_batch(rs, batch)
    # Batched and single programs round differently: entries that come from cancellations
    # (eq. 21's residual, jvp rates near zero) agree to 1e-10 of their field's scale.
    rounding = ("residual", "residual_rel", "dV_rel")
    for i in range(3):
        a_i = theory.analyze(one[i], scs[i])
        b_i = jax.tree_util.tree_map(lambda a: a[i], ab)
        for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a_i)[0],
                                jax.tree_util.tree_leaves(b_i)):
            x, y = np.asarray(x), np.asarray(y)
            if jax.tree_util.keystr(path).split(".")[-1] in rounding:
                assert np.abs(x - y).max() < 1e-11, path
                continue
            fin = y[np.isfinite(y)] if y.dtype.kind == "f" else y
            scale = np.abs(fin).max(initial=0.0) if fin.size else 0.0
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-10 * scale, err_msg=str(path))
    assert np.all(np.asarray(ab.summary.frac_violated) == 0)
    assert np.ptp(np.asarray(ab.constants.beta_1)) > 0   # the plants differ


@pytest.mark.slow
def test_the_paper_arm_with_a_pattern():
    """The checks run on the arm's model, so the paper's arm with four feature points and the
    least-squares law (docs/model.md §10) is covered as the planar arms are: eq. (21) and
    eq. (24) hold to rounding along 0.5 s (tolerances as for one point), eps = eps_paper +
    eps_rotation (both jvps of the law), and with 8 image errors for 2 joints there is no
    image-error bound (Prop. 5.1 (c) needs J square)."""
    from jaxvs.presets import pattern_scenario

    sc = pattern_scenario(dtype="float64", duration=0.5)
    a = theory.analyze(jaxvs.simulate(sc, save_every=5), sc)
    tr = a.trace
    assert np.all(np.asarray(tr.valid)) and tr.H.shape[-2:] == (2, 2)
    scale = max(_max_norm(tr.KC_nu, slice(None)), _max_norm(tr.Y_theta, slice(None)))
    assert _max_norm(tr.residual, slice(None)) < 1e-11 * scale
    dV, dV24 = np.asarray(tr.dV), np.asarray(tr.dV_eq24)
    assert np.abs(dV - dV24).max() < 1e-11 * np.abs(dV).max()
    gap = np.asarray(tr.eps - tr.eps_paper - tr.eps_rotation)
    assert np.abs(gap).max() < 1e-10 * np.abs(np.asarray(tr.eps)).max()
    assert np.isnan(float(a.summary.e_bound)) and float(a.summary.frac_violated) == 0.0
