"""The general planar n-link arm (docs/model.md §14), each check against an independent fact.

Tolerances (float64):
- RTOL = 1e-12: two formulations of the same algebra (closed forms, a recursive Newton–Euler,
  jaxvs.model.dynamics, autodiff) on O(1e-3)–O(1e3) quantities differ by rounding only.
- FD_RTOL = 1e-7: central differences with h = 1e-6 (truncation O(h²), rounding O(eps/h)), as
  in tests/test_camera.py.
- BATCH_RTOL = 1e-13: a vmapped batch runs the same operations as single evaluations; XLA may
  fuse or contract them differently, a few ulps.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import Camera, Plant, ScenarioError

from jaxvs.analysis import inertia
from jaxvs.model import camera, dynamics
from jaxvs.model import planar as arm
from jaxvs.sim.integrators import rk4

RTOL = 1e-12
FD_RTOL = 1e-7
BATCH_RTOL = 1e-13
H_FD = 1e-6


def random_arm(rng, n, payload=True):
    l = rng.uniform(0.2, 0.6, n)
    return arm.planar_arm(l=l, m=rng.uniform(1.0, 10.0, n), lc=rng.uniform(0.1, 0.9, n) * l,
                          I=rng.uniform(0.01, 0.5, n),
                          payload=rng.uniform(0.0, 2.0) if payload else 0.0,
                          gravity=9.81)


def states(rng, n, k=4):
    return [rng.uniform(-3, 3, n) for _ in range(k)]


def close(a, b, rtol=RTOL):
    """``|a - b| <= rtol * max|b|`` elementwise (a scale-aware absolute tolerance)."""
    b = np.asarray(b)
    np.testing.assert_allclose(np.asarray(a), b, rtol=rtol, atol=rtol * (np.abs(b).max() + 1e-300))


# --- an independent recursive Newton–Euler (planar, with the payload as a point mass) ----------

def rne(a, q, dq, ddq, gravity=None):
    """Joint torques of the planar chain with the tip payload as a separate point mass."""
    l, m, lc, I = (np.asarray(getattr(a, k), float) for k in ("l", "m", "lc", "I"))
    g = a.gravity if gravity is None else gravity
    phi, w, al = np.cumsum(q), np.cumsum(dq), np.cumsum(ddq)
    n = len(l)
    perp = lambda r: np.array([-r[1], r[0]])  # noqa: E731 (k × r)
    cross = lambda r, f: r[0] * f[1] - r[1] * f[0]  # noqa: E731
    a_o = np.array([0.0, g])  # the base accelerates upwards at g: gravity on every body
    ac, rc, re = [], [], []
    for k in range(n):
        u = np.array([np.sin(phi[k]), -np.cos(phi[k])])
        rc.append(lc[k] * u)
        re.append(l[k] * u)
        ac.append(a_o + al[k] * perp(rc[k]) - w[k] ** 2 * rc[k])
        a_o = a_o + al[k] * perp(re[k]) - w[k] ** 2 * re[k]
    f_next = a.payload * a_o  # force of link n on the payload at its tip
    n_next = 0.0
    tau = np.zeros(n)
    for k in range(n - 1, -1, -1):
        fk = f_next + m[k] * ac[k]
        nk = n_next + cross(re[k], f_next) + cross(rc[k], m[k] * ac[k]) + I[k] * al[k]
        tau[k] = nk
        f_next, n_next = fk, nk
    return tau


@pytest.mark.parametrize("n", [2, 3, 4])
def test_equation_of_motion_against_newton_euler(n):
    """H q'' + C q' + g = tau of a recursive Newton–Euler at random states (payload included)."""
    rng = np.random.default_rng(10 + n)
    for _ in range(4):
        a = random_arm(rng, n)
        q, dq, ddq = rng.uniform(-np.pi, np.pi, n), rng.uniform(-3, 3, n), rng.uniform(-5, 5, n)
        H, C, g = arm.hcg(a, q, dq)
        lhs = np.asarray(H) @ ddq + np.asarray(C) @ dq + np.asarray(g)
        close(lhs, rne(a, q, dq, ddq))
        close(arm.inverse_dynamics(a, q, dq, ddq), rne(a, q, dq, ddq))


@pytest.mark.parametrize("n", [2, 3, 4])
def test_inertia_against_newton_euler_columns(n):
    """Column j of H is the Newton–Euler torque for q' = 0, q'' = e_j and no gravity; H is
    symmetric positive definite."""
    rng = np.random.default_rng(20 + n)
    a = random_arm(rng, n)
    q = rng.uniform(-np.pi, np.pi, n)
    ref = np.stack([rne(a, q, np.zeros(n), e, gravity=0.0) for e in np.eye(n)], -1)
    H = np.asarray(arm.inertia(a, q))
    close(H, ref)
    np.testing.assert_array_equal(H, H.T)
    assert np.linalg.eigvalsh(H).min() > 0
    close(arm.gravity(a, q), rne(a, q, np.zeros(n), np.zeros(n)))


# --- n = 2 is the paper's arm --------------------------------------------------------------------

def random_plant(rng):
    f = lambda v: v * rng.uniform(0.5, 1.5)  # noqa: E731
    return Plant(m1=f(23.9), m2=f(4.44), lc1=f(0.091), lc2=f(0.105), I1=f(1.27), I2=f(0.24),
                 l1=f(0.45), l2=f(0.55), payload=rng.uniform(0, 2.0),
                 friction_viscous=rng.uniform(0, 1, 2), friction_coulomb=rng.uniform(0, 1, 2))


@pytest.mark.parametrize("seed", range(3))
def test_two_links_equal_the_paper_closed_forms(seed):
    """arm_from_plant(plant) gives jaxvs.model.dynamics' H, C, g, q'', friction and (through the
    theta maps and the equal columns of docs/model.md §2) its regressor."""
    rng = np.random.default_rng(seed)
    p = random_plant(rng)
    a = arm.arm_from_plant(p)
    assert a.n == 2
    q, dq, qa, qb = states(rng, 2)
    tau = rng.normal(size=2) * 20
    close(arm.inertia(a, q), dynamics.inertia(p, q))
    close(arm.coriolis(a, q, dq), dynamics.coriolis(p, q, dq))
    close(arm.gravity(a, q), dynamics.gravity(p, q))
    close(arm.forward_dynamics(a, q, dq, tau), dynamics.forward_dynamics(p, q, dq, tau))
    close(arm.friction(a, dq), dynamics.friction(p, dq))
    for x, y in zip(arm.hcg(p, q, dq), arm.hcg(a, q, dq)):
        close(y, x)
    # Parameters: general (6) and paper (7) vectors map into each other.
    t6, t7 = np.asarray(arm.theta_from_arm(a)), np.asarray(dynamics.theta_from_plant(p))
    close(arm.theta_to_paper(t6), t7)
    close(arm.theta_from_paper(t7), t6)
    ps = p.replace(payload_step=0.8)
    close(arm.theta_to_paper(np.stack(arm.theta_after_step(arm.arm_from_plant(ps)))),
          np.stack(dynamics.theta_after_step(ps)))
    # Regressor: Y6 columns are Y7's (m1 lc1² + I1 <-> columns 1 = 6, m2 lc2² + I2 <-> 3 = 7).
    Y6 = np.asarray(arm.regressor(a, q, dq, qa, qb))
    Y7 = np.asarray(dynamics.regressor(p, q, dq, qa, qb))
    close(Y6, np.stack([Y7[:, 0], Y7[:, 1], 0 * Y7[:, 0], Y7[:, 2], Y7[:, 3], Y7[:, 4]], -1))
    th6 = rng.uniform(0.1, 2.0, 6)  # any theta: Y7 theta_to_paper(theta) = Y6 theta
    close(Y7 @ np.asarray(arm.theta_to_paper(th6)), Y6 @ th6)


def test_theta_after_step_adds_the_step_to_the_payload():
    a = random_arm(np.random.default_rng(5), 3).replace(payload_step=0.9)
    close(arm.theta_after_step(a),
          arm.theta_components(a.replace(payload=a.payload + 0.9)))
    assert not np.allclose(arm.theta_after_step(a), arm.theta_components(a))


# --- identities ---------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [2, 3, 4])
def test_hdot_minus_2c_is_skew(n):
    """Property 3.1: H' - 2C skew, H' the time derivative along q' (jax.jvp)."""
    rng = np.random.default_rng(30 + n)
    a = random_arm(rng, n)
    for _ in range(5):
        q, dq = rng.uniform(-np.pi, np.pi, n), rng.uniform(-3, 3, n)
        _, hdot = jax.jvp(lambda x: arm.inertia(a, x), (q,), (dq,))
        N = np.asarray(hdot - 2 * arm.coriolis(a, q, dq))
        scale = np.abs(hdot).max()
        assert scale > 0
        np.testing.assert_allclose(N + N.T, 0, atol=RTOL * scale * 10)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_regressor_is_the_linear_parametrisation(n):
    """Y theta = H qa + C qb + g; Y equals d(H qa + C qb + g)/d theta by autodiff of the
    matrix-free form; Y^T v; the column of m_1 is zero."""
    rng = np.random.default_rng(40 + n)
    a = random_arm(rng, n)
    q, dq, qa, qb = states(rng, n)
    Y = np.asarray(arm.regressor(a, q, dq, qa, qb))
    assert Y.shape == (n, 3 * n)
    theta = np.asarray(arm.theta_from_arm(a))
    H, C, g = (np.asarray(x) for x in arm.hcg(a, q, dq))
    close(Y @ theta, H @ qa + C @ qb + g)
    tr = arm.arm_trig(tuple(q))
    l = tuple(np.asarray(a.l))

    def f(th):
        return jnp.stack(arm.dynamics_terms(tuple(th[i] for i in range(3 * n)), l, a.gravity,
                                            tr, tuple(dq), tuple(qa), tuple(qb)))
    close(Y, jax.jacfwd(f)(jnp.asarray(theta)))
    np.testing.assert_array_equal(Y[:, 2], 0.0)  # m_1 does not enter the dynamics
    rows = arm.regressor_terms(l, a.gravity, tr, tuple(dq), tuple(qa), tuple(qb))
    v = rng.normal(size=n)
    close(np.stack(arm.regressor_transpose_apply(rows, tuple(v))), Y.T @ v)
    close(np.stack(arm.regressor_apply(rows, tuple(theta))), Y @ theta)


@pytest.mark.parametrize("n", [3, 4])
def test_forward_dynamics_inverts_the_equation_of_motion(n):
    rng = np.random.default_rng(50 + n)
    a = random_arm(rng, n)
    q, dq, tau = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n) * 20
    ddq = arm.forward_dynamics(a, q, dq, tau)
    close(rne(a, q, dq, np.asarray(ddq)), tau)
    assert jnp.asarray(ddq).shape == (n,)


def energy(a, q, dq):
    """Total energy from the link centres of mass and the payload (independent of the module)."""
    l, m, lc, I = (np.asarray(getattr(a, k), float) for k in ("l", "m", "lc", "I"))
    phi, w = jnp.cumsum(q), jnp.cumsum(dq)
    p, v, e = jnp.zeros(2), jnp.zeros(2), 0.0
    for k in range(len(l)):
        u = jnp.stack([jnp.sin(phi[k]), -jnp.cos(phi[k])])
        du = jnp.stack([jnp.cos(phi[k]), jnp.sin(phi[k])]) * w[k]
        pc, vc = p + lc[k] * u, v + lc[k] * du
        e = e + 0.5 * m[k] * vc @ vc + 0.5 * I[k] * w[k] ** 2 + m[k] * a.gravity * pc[1]
        p, v = p + l[k] * u, v + l[k] * du
    return e + 0.5 * a.payload * v @ v + a.payload * a.gravity * p[1]


def test_energy_is_conserved_to_rk4_order():
    """tau = 0, no friction: max |E(t) - E(0)| over 0.25 s falls ~16x when dt halves (RK4's
    order 4), and the module's kinetic + potential energy is the independent formula's."""
    a = random_arm(np.random.default_rng(7), 3)
    x0 = (jnp.array([0.9, -0.7, 1.3]), jnp.array([2.0, -1.5, 2.5]))
    close(arm.kinetic_energy(a, *x0) + arm.potential_energy(a, x0[0]), energy(a, *x0))

    def f(x, t):
        return (x[1], arm.forward_dynamics(a, x[0], x[1], jnp.zeros(3))), None

    @functools.partial(jax.jit, static_argnums=1)
    def drift(dt, steps):
        def step(x, _):
            x, _ = rk4(f, x, 0.0, dt)
            return x, energy(a, *x)
        _, es = jax.lax.scan(step, x0, None, length=steps)
        return jnp.max(jnp.abs(es - energy(a, *x0)))

    T, steps = 0.25, (50, 100, 200)  # dt = 5, 2.5, 1.25 ms (16x within 5% here)
    errs = [float(drift(T / k, k)) for k in steps]
    rounding = np.finfo(float).eps * steps[-1] * float(abs(energy(a, *x0)))
    assert errs[-1] > 100 * rounding, (errs, rounding)  # truncation, not rounding, measured
    for e1, e2 in zip(errs, errs[1:]):
        assert 14.0 < e1 / e2 < 18.0, errs


# --- payload -------------------------------------------------------------------------------------

def test_payload_is_a_change_of_link_n():
    """A tip payload m_p is link n with mass m + m_p, centre of mass (m lc + m_p l)/(m + m_p)
    and the inertia about joint n conserved; H gains m_p J_tip^T J_tip."""
    rng = np.random.default_rng(8)
    base = random_arm(rng, 3, payload=False)
    mp = 1.7
    loaded = base.replace(payload=mp)
    l, m, lc, I = (np.asarray(getattr(base, k)) for k in ("l", "m", "lc", "I"))
    mn = m[-1] + mp
    lcn = (m[-1] * lc[-1] + mp * l[-1]) / mn
    In = I[-1] + m[-1] * lc[-1] ** 2 + mp * l[-1] ** 2 - mn * lcn ** 2
    explicit = base.replace(m=np.r_[m[:-1], mn], lc=np.r_[lc[:-1], lcn], I=np.r_[I[:-1], In])
    close(arm.effective_last_link(loaded), (mn, lcn, In))
    close(arm.theta_from_arm(loaded), arm.theta_from_arm(explicit))
    q, dq = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-2, 2, 3)
    close(arm.inertia(loaded, q), arm.inertia(explicit, q))
    jt = np.asarray(jax.jacfwd(lambda x: arm.end_effector(base, x))(q))
    close(arm.inertia(loaded, q), np.asarray(arm.inertia(base, q)) + mp * jt.T @ jt)
    close(arm.kinetic_energy(loaded, q, dq),
          arm.kinetic_energy(base, q, dq) + 0.5 * mp * np.sum((jt @ dq) ** 2))
    close(arm.gravity(loaded, q), np.asarray(arm.gravity(base, q)) + mp * base.gravity * jt[1])


# --- camera -------------------------------------------------------------------------------------

def central(f, x, dx):
    return (np.asarray(f(x + H_FD * dx)) - np.asarray(f(x - H_FD * dx))) / (2 * H_FD)


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 3, 4])
def test_image_jacobian_against_autodiff_and_finite_differences(n):
    rng = np.random.default_rng(60 + n)
    a, cam = random_arm(rng, n), Camera()
    q = rng.uniform(-1.5, 1.5, n)
    so = np.asarray(arm.end_effector(a, q)) + rng.normal(0, 0.05, 2)
    # The projection itself, from the tip and camera angle written out here.
    phi = np.cumsum(q)
    p = np.array([np.sum(np.asarray(a.l) * np.sin(phi)), -np.sum(np.asarray(a.l) * np.cos(phi))])
    c, s = np.cos(phi[-1]), np.sin(phi[-1])
    close(arm.project(a, cam, q, so), cam.kc * np.array([[c, s], [-s, c]]) @ (so - p))
    proj = lambda x: arm.project(a, cam, x, so)  # noqa: E731
    J = np.asarray(arm.image_jacobian(a, cam, q, so))
    assert J.shape == (2, n)
    close(J, jax.jacfwd(proj)(q))
    fd = np.stack([central(proj, q, e) for e in np.eye(n)], -1)
    close(J, fd, FD_RTOL)
    close(arm.object_jacobian(cam, q), jax.jacfwd(lambda x: arm.project(a, cam, q, x))(so))
    close(arm.tip_jacobian(a, q), jax.jacfwd(lambda x: arm.end_effector(a, x))(q))
    # J' is the derivative of J along (q', v_o).
    dq, v = rng.normal(size=n), rng.normal(size=2) * 0.2
    _, jdot = jax.jvp(lambda x, y: arm.image_jacobian(a, cam, x, y), (q, so), (dq, v))
    close(arm.image_jacobian_rate(a, cam, q, dq, so, v), jdot)
    _, jodot = jax.jvp(lambda x: arm.object_jacobian(cam, x), (q,), (dq,))
    close(arm.object_jacobian_rate(cam, q, dq), jodot)
    # Reconstruction inverts the projection.
    tr = arm.arm_trig(tuple(q))
    pt = arm.end_effector_terms(tuple(np.asarray(a.l)), tr)
    xi = arm.project_terms(cam.kc, tr, pt, tuple(so))
    close(np.stack(arm.reconstruct_terms(cam.kc, tr, pt, xi)), so)


def test_image_jacobian_two_links_equals_the_paper_camera():
    rng = np.random.default_rng(9)
    p, cam = random_plant(rng), Camera()
    a = arm.arm_from_plant(p)
    q, dq = rng.uniform(-2, 2, 2), rng.normal(size=2)
    so, v = np.array([0.62, -0.41]), rng.normal(size=2) * 0.2
    close(arm.project(a, cam, q, so), camera.project(p, cam, q, so))
    close(arm.image_jacobian(a, cam, q, so), camera.image_jacobian(p, cam, q, so))
    close(arm.image_jacobian_rate(a, cam, q, dq, so, v),
          camera.image_jacobian_rate(p, cam, q, dq, so, v))
    close(arm.object_jacobian(cam, q), camera.object_jacobian(cam, q))
    close(arm.object_jacobian_rate(cam, q, dq), camera.object_jacobian_rate(cam, q, dq))
    # And the component forms, entry by entry (camera.image_jacobian_terms: J11, J12, J21, J22).
    tr = arm.arm_trig(tuple(q))
    xi = camera.project(p, cam, q, so)
    J = arm.image_jacobian_terms(cam.kc, (p.l1, p.l2), tr, tuple(xi))
    ref = camera.image_jacobian_terms(cam.kc, p.l1, p.l2, np.cos(q[1]), np.sin(q[1]), *xi)
    close(np.array([J[0][0], J[0][1], J[1][0], J[1][1]]), np.array(ref))


# --- Section 5 constants -------------------------------------------------------------------------

def test_inertia_extremes_two_links_equal_the_closed_form():
    """For n = 2 the extremes lie at q2 = 0, pi (jaxvs.analysis.inertia.two_link_extremes)."""
    p = random_plant(np.random.default_rng(11))
    a = arm.arm_from_plant(p)
    ex = inertia.inertia_extremes(arm.theta_from_arm(a), a.l)
    hmax, hmin = inertia.two_link_extremes(tuple(dynamics.theta_from_plant(p)), p.l1)
    close(ex.lam_max, hmax)
    close(ex.lam_min, hmin)
    close(inertia.sup_inertia_eig(a), hmax)


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 4])
def test_inertia_extremes_bound_every_sample_and_are_attained(n):
    """sup lambda_max(H) is >= lambda_max at 3000 random poses, is lambda_max(H) at the
    returned pose, and that pose is stationary (central differences); likewise inf
    lambda_min; a coarse grid without the extreme's pose on it refines to the same values."""
    rng = np.random.default_rng(70 + n)
    a = random_arm(rng, n)
    ex = inertia.inertia_extremes(arm.theta_from_arm(a), a.l)
    qs = rng.uniform(-np.pi, np.pi, (3000, n))
    ev = np.linalg.eigvalsh(np.asarray(arm.inertia(a, qs)))
    lmax, lmin = float(ex.lam_max), float(ex.lam_min)
    assert lmax >= ev[:, -1].max() * (1 - RTOL) and lmin <= ev[:, 0].min() * (1 + RTOL)
    # An odd coarse grid (0 is not on it): the local refinement finds the same extremes.
    odd = inertia.inertia_extremes(arm.theta_from_arm(a), a.l, points=7)
    close(odd.lam_max, lmax)
    close(odd.lam_min, lmin)
    for lam, qx, i in ((lmax, ex.q_max, -1), (lmin, ex.q_min, 0), (lmax, odd.q_max, -1)):
        qx = np.asarray(qx)
        eig = lambda x: np.linalg.eigvalsh(np.asarray(arm.inertia(a, x)))[i]  # noqa: E731
        close(eig(qx), lam)
        grad = np.array([(eig(qx + 1e-4 * e) - eig(qx - 1e-4 * e)) / 2e-4 for e in np.eye(n)])
        assert np.abs(grad).max() < 1e-6 * lam, grad  # curvature * 1e-4² is ~1e-8 lam


# --- batching ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_jit_and_vmap_equal_single_evaluations():
    rng = np.random.default_rng(12)
    n, B = 3, 5
    arms = [random_arm(rng, n) for _ in range(B)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *arms)
    q, dq, qa, qb = (rng.uniform(-3, 3, (B, n)) for _ in range(4))
    so = rng.normal(size=(B, 2)) * 0.3
    cam = Camera()

    def everything(a, q, dq, qa, qb, so):
        H, C, g = arm.hcg(a, q, dq)
        return (H, C, g, arm.regressor(a, q, dq, qa, qb), arm.forward_dynamics(a, q, dq, qa),
                arm.image_jacobian(a, cam, q, so), arm.theta_from_arm(a),
                inertia.sup_inertia_eig(a, points=12, rounds=8))

    out = jax.jit(jax.vmap(everything))(batch, q, dq, qa, qb, so)
    lead = jax.jit(everything)(batch, q, dq, qa, qb, so)  # leading batch axes, no vmap
    one = jax.jit(everything)
    for b in range(B):
        single = one(arms[b], q[b], dq[b], qa[b], qb[b], so[b])
        for x, y, z in zip(out, lead, single):
            close(x[b], z, BATCH_RTOL)
            close(y[b], z, BATCH_RTOL)
    assert batch.n == n


# --- validation ----------------------------------------------------------------------------------

@pytest.mark.parametrize("change, field", [
    (dict(m=np.array([1.0, -2.0, 3.0])), "plant.m"),
    (dict(lc=np.array([0.1, 0.0, 0.1])), "plant.lc"),
    (dict(I=np.array([0.1, np.nan, 0.1])), "plant.I"),
    (dict(l=np.array([0.1, 0.2])), "plant.m"),  # m no longer matches n = 2
    (dict(l=np.array([0.3]), m=np.array([1.0]), lc=np.array([0.1]), I=np.array([0.1]),
          friction_viscous=np.zeros(1), friction_coulomb=np.zeros(1)), "plant.l"),
    (dict(friction_coulomb=np.zeros(2)), "plant.friction_coulomb"),
    (dict(payload=-1.0), "plant.payload"),
    (dict(gravity=np.inf), "plant.gravity"),
])
def test_validation_names_the_field(change, field):
    arm.validate_arm(arm.PlanarArm())  # the preset is valid
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        arm.validate_arm(arm.PlanarArm().replace(**change))


def test_planar_arm_fills_friction_for_any_n():
    a = arm.planar_arm(l=[0.3] * 4, m=[2.0] * 4, lc=[0.1] * 4, I=[0.05] * 4)
    assert a.n == 4 and np.shape(a.friction_viscous) == (4,)
    np.testing.assert_array_equal(arm.friction(a, jnp.ones(4)), 0.0)
    fv, fc = np.array([0.1, 0.2, 0.3, 0.4]), np.array([1.0, 0.5, 0.2, 0.1])
    dq = np.linspace(-1, 1, 4)
    close(arm.friction(a.replace(friction_viscous=fv, friction_coulomb=fc), dq),
          fv * dq + fc * np.tanh(dq / 0.01))
