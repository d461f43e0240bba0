"""The closed loop on a planar n-link arm (docs/model.md §14), each check against an
independent fact.

Tolerances (float64):
- SAME_LOOP = 1e-9: the paper's arm and the general arm at n = 2 are the same closed loop
  written twice (the paper's closed forms of §2, §3, §6 against the arm's absolute-angle
  forms); they differ by rounding (1e-16 relative per operation), which a contracting closed
  loop carries along without growth. Measured (3 s; 1 s for the hardware case): up to 5e-15
  in the final state, 2e-11 N m in torques of up to 670 N m, 2e-12 px in the image error.
- LAW_RTOL = 1e-10: the closed-form qr'' against a jax.jvp of qr', and qr' against NumPy's
  least squares, on quantities of order 1-100 with J^T J of condition number up to about 1e3.
- BATCH_RTOL = 1e-12: a vmapped batch runs the same operations as single runs, XLA may fuse
  them differently (a few ulps, carried over a short run).
- FD_RTOL = 1e-5: a central difference with a relative step of 1e-5 (truncation ~1e-10 of the
  second derivative's scale, rounding ~1e-11 / 1e-5) of a metric summed over 200 steps.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs import ScenarioError
from jaxvs.analysis import theory
from jaxvs.analysis import inertia
from jaxvs.model import baselines, features
from jaxvs.model import planar as arm
from jaxvs.sim import closed_loop, rollout
from jaxvs.sim.scenario import field_shapes, scenario_to_dict

SAME_LOOP = 1e-9
LAW_RTOL = 1e-10
BATCH_RTOL = 1e-12
FD_RTOL = 1e-5


def three_link(**changes):
    return jaxvs.three_link_scenario(dtype="float64", **changes)


def _no_adaptation(sc):
    z = lambda a: np.zeros_like(np.asarray(a, np.float64))  # noqa: E731
    law = sc.controller
    return sc.replace(controller=law.replace(Gamma=z(law.Gamma), L=z(law.L)))


def as_general_arm(sc):
    """The paper-plant scenario ``sc`` with the same model on a 2-link PlanarArm: the plant by
    arm.arm_from_plant, theta_hat0 by arm.theta_from_paper (the same H, C, g), Gamma = L = 0
    (6 × 6: the two parametrisations' adaptation laws differ, their fixed models do not)."""
    sc = _no_adaptation(sc)
    law = sc.controller
    return sc.replace(plant=arm.arm_from_plant(sc.plant),
                      controller=law.replace(
                          theta_hat0=np.asarray(arm.theta_from_paper(law.theta_hat0)),
                          Gamma=np.zeros((6, 6)), L=np.zeros((6, 6))))


TWO_LINK_CASES = {
    "continuous, one point": (jaxvs.paper_scenario(dtype="float64", duration=3.0), None),
    "digital 2 ms, 100 Hz camera, 10 ms latency": (jaxvs.paper_scenario(
        dtype="float64", duration=3.0, control_period=2e-3,
        sensor=jaxvs.Sensor(frame_rate=100.0, latency=0.01)), None),
    "pattern of 4 points": (jaxvs.paper_scenario(dtype="float64", duration=3.0).replace(
        pattern=jaxvs.square_pattern(jaxvs.paper_scenario())), None),
    "hardware: noise, latency, limits, friction, payload step": (jaxvs.realistic_scenario(
        dtype="float64", duration=1.0,
        sensor=jaxvs.realistic_scenario().sensor.replace(quantize=0.0),
        plant=jaxvs.realistic_scenario().plant.replace(payload_step=0.5, payload_time=0.4)),
        jax.random.key(1)),
}


@pytest.mark.parametrize("case", list(TWO_LINK_CASES))
def test_two_link_arm_is_the_paper_arm(case):
    """n = 2, Gamma = L = 0 and the same model: the general arm's closed loop is the paper's.

    The one-point arm uses the square law qr' = J^-1 a, qr'' = J^-1 (a' - J' qr') with the
    arm's J (features.arm_reference_terms): it is eq. (16)-(17) of the paper's controller
    with J, J' of the same camera model from the absolute angles; the n = 2 arm with a
    pattern uses the least-squares law in closed form, the paper's pattern a jax.jvp of it
    (docs/model.md §10). theta_hat0 maps to the same H, C, g (arm.theta_from_paper), the
    plant to the same dynamics (arm.arm_from_plant): the two loops are equal to rounding
    (SAME_LOOP)."""
    sc, key = TWO_LINK_CASES[case]
    a, b = _no_adaptation(sc), as_general_arm(sc)
    ra = jaxvs.simulate(a, save_every=50, key=key)
    rb = jaxvs.simulate(b, save_every=50, key=key)
    assert int(ra.metrics.status) == int(rb.metrics.status) == 0
    for f in ("q", "dq", "z", "dz", "xi_o", "dxi_o", "xi", "xi_err", "tau", "ee", "clearance"):
        x, y = np.asarray(getattr(ra, f)), np.asarray(getattr(rb, f))
        np.testing.assert_allclose(y, x, rtol=SAME_LOOP, atol=SAME_LOOP * (np.abs(x).max() + 1))
    for m in ("ise", "effort", "max_err", "min_clearance", "max_tau"):
        np.testing.assert_allclose(float(getattr(rb.metrics, m)), float(getattr(ra.metrics, m)),
                                   rtol=SAME_LOOP)
    # the fixed estimates are the same model: theta_hat stays theta_hat0 in both
    np.testing.assert_array_equal(np.asarray(rb.final.theta_hat),
                                  np.asarray(b.controller.theta_hat0))


def test_hcg_for_either_plant_kind():
    """jaxvs.dynamics.hcg: the paper's Plant gives §2's closed forms, its PlanarArm twin the
    same matrices (RTOL 1e-12: the same algebra in two forms)."""
    rng = np.random.default_rng(3)
    plant = jaxvs.Plant()
    twin = arm.arm_from_plant(plant)
    for _ in range(3):
        q, dq = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
        H, C, g = jaxvs.dynamics.hcg(plant, q, dq)
        np.testing.assert_allclose(H, jaxvs.dynamics.inertia(plant, q), rtol=1e-12)
        np.testing.assert_allclose(C, jaxvs.dynamics.coriolis(plant, q, dq), rtol=1e-12)
        np.testing.assert_allclose(g, jaxvs.dynamics.gravity(plant, q), rtol=1e-12)
        for u, v in zip(jaxvs.dynamics.hcg(twin, q, dq), (H, C, g)):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12 * np.abs(v).max())
    H3, C3, g3 = jaxvs.dynamics.hcg(arm.PlanarArm(), np.ones(3), np.ones(3))
    assert H3.shape == C3.shape == (3, 3) and g3.shape == (3,)


# --- the law on the arm ------------------------------------------------------------------------

def _law_inputs(rng, n, m):
    l = tuple(rng.uniform(0.2, 0.5, n))
    q = tuple(rng.uniform(-1.0, 1.0, n) + np.array([0.0, 1.2, -0.7][:n]))
    dq = tuple(rng.normal(0, 0.5, n))
    xis = tuple(tuple(rng.normal(0, 40.0, 2)) for _ in range(m))
    e = tuple(tuple(rng.normal(0, 5.0, 2)) for _ in range(m))
    pairs = [tuple(rng.normal(0, s, 2)) for s in (3.0, 20.0, 0.2, 0.5)]
    Lam = ((15.0, 1.0), (1.0, 12.0))
    return Lam, 1163.6, l, q, dq, xis, e, *pairs


@pytest.mark.parametrize("n,m", [(2, 1), (2, 4), (3, 2), (3, 3)])
def test_arm_law_against_least_squares_and_its_jvp(n, m):
    """qr' is the least-squares solution of the stacked system J qr' = (xi_o' - J_o v^ +
    Lambda e_j)_j (NumPy's lstsq on the dense J of arm.image_jacobian_terms), and the closed
    form qr'' is the jax.jvp of qr' along (q', xi_j' = J_j q' + J_o v^, e'^_j, xi_o'', dv^)
    (docs/model.md §10, §14). LAW_RTOL."""
    rng = np.random.default_rng(10 * n + m)
    Lam, kc, l, q, dq, xis, e, dxo, ddxo, v, dv = _law_inputs(rng, n, m)
    tr = arm.arm_trig(q)
    dqr, ddqr, det = features.arm_reference_terms(Lam, kc, l, tr, dq, xis, e, dxo, ddxo, v, dv)

    phi = float(np.sum(q))
    c, s = np.cos(phi), np.sin(phi)
    RT = np.array([[c, s], [-s, c]])
    J = np.concatenate([np.array(arm.image_jacobian_terms(kc, l, tr, xi)) for xi in xis])
    a = np.concatenate([np.asarray(dxo) - kc * RT @ np.asarray(v) + np.asarray(Lam) @ ej
                        for ej in e])
    ls = np.linalg.lstsq(J, a, rcond=None)[0]
    np.testing.assert_allclose(np.array(dqr), ls, rtol=LAW_RTOL, atol=LAW_RTOL * np.abs(ls).max())
    want_det = np.linalg.det(J) if 2 * m == n else np.linalg.det(J.T @ J)
    np.testing.assert_allclose(float(det), want_det, rtol=1e-9)

    def rate(q, xis, e, dxo, v):
        return jnp.stack(features.arm_reference_terms(Lam, kc, l, arm.arm_trig(q), dq, xis, e,
                                                      dxo, ddxo, v, dv)[0])

    jov = kc * RT @ np.asarray(v)
    dxis = tuple(tuple(np.array(arm.image_jacobian_terms(kc, l, tr, xi)) @ np.asarray(dq) + jov)
                 for xi in xis)
    de = tuple(tuple(np.asarray(dxo) - np.asarray(d)) for d in dxis)
    _, jv = jax.jvp(rate, (q, xis, e, dxo, v), (dq, dxis, de, ddxo, dv))
    np.testing.assert_allclose(np.array(ddqr), np.asarray(jv), rtol=LAW_RTOL,
                               atol=LAW_RTOL * np.abs(np.asarray(jv)).max())


# --- the three-link preset ---------------------------------------------------------------------

def test_three_link_preset_values():
    """SPEC §14: the camera starts centred on s_o(0) (q0 is given to 1e-6 rad, so 1e-6 m) at a
    camera angle of 8.50°, two points at (±0.05, 0) m whose desired images are the pattern
    seen there (docs/model.md §10), |sin q2(0)| = det_rel = 0.802 (exact camera)."""
    sc = jaxvs.three_link_scenario()
    assert isinstance(sc.plant, jaxvs.PlanarArm) and sc.plant.n == 3
    p0 = np.asarray(arm.end_effector(sc.plant, sc.q0))
    s0 = np.asarray(sc.path.center) + [float(sc.path.radius), 0.0]
    np.testing.assert_allclose(p0, s0, atol=1e-6)
    phi = float(np.sum(sc.q0))
    assert abs(np.degrees(phi) - 8.50) < 0.005
    kc = float(sc.camera_model.kc)
    c, s = np.cos(phi), np.sin(phi)
    np.testing.assert_allclose(sc.pattern.offsets, [[0.05, 0.0], [-0.05, 0.0]])
    np.testing.assert_allclose(sc.pattern.xi_d, kc * np.array([[c, -s], [-c, s]]) * 0.05,
                               rtol=1e-12)
    theta = np.asarray(arm.theta_from_arm(sc.plant))
    np.testing.assert_allclose(sc.controller.theta_hat0, 0.6 * theta, rtol=1e-15)
    assert np.shape(sc.controller.Gamma) == (9, 9) and np.shape(sc.controller.K) == (3, 3)
    det = float(jaxvs.sim.validation.start_det_rel(sc))
    np.testing.assert_allclose(det, abs(np.sin(sc.q0[1])), rtol=1e-6)


@pytest.mark.slow
def test_three_link_preset_runs_20s_and_its_error_settles():
    """The preset over its 20 s in float64 (RK4, 1 ms) runs without failure; the RMS image
    error settles into a small ball. Against SPEC §14's independent implementation (largest
    RMS error after 2 s 4.27 px, ISE 68.9 px² s, min clearance 0.0930 m, peak torque about
    133 N m): within 0.5 % (SPEC's figures are rounded to 3 digits, 0.1 %) and 0.1 mm; measured
    4.2668 px, 68.876 px² s, 0.092994 m, 133.13 N m."""
    sc = three_link()
    r = jaxvs.simulate(sc, save_every=100)
    m = r.metrics
    assert int(m.status) == 0 and np.isinf(float(m.t_fail))
    assert abs(float(m.max_err) - 4.27) < 0.005 * 4.27
    assert abs(float(m.ise) - 68.9) < 0.005 * 68.9
    assert abs(float(m.min_clearance) - 0.0930) < 1e-4
    assert abs(float(m.max_tau) - 133.0) < 0.01 * 133.0
    e = np.linalg.norm(np.asarray(r.xi_err), axis=-1)
    t = np.asarray(r.t)
    assert e[t >= 2.0].max() < 5.0 and np.sqrt(np.mean(e[t >= 15.0] ** 2)) < 3.0
    q2 = np.asarray(r.q)[:, 1]
    assert np.abs(np.sin(q2)).min() > 0.7  # far from the singularity q2 = 0, pi (SPEC: 0.735)


@pytest.mark.slow
def test_ibvs_on_three_links():
    """IBVS (docs/model.md §12) with the arm's gravity model: tau = K (qr' - q') + g(q;
    theta^(0)), where g(q; theta^) = Y(q, 0, 0, 0) theta^ (Property 3.2, arm.regressor) and
    qr' the array form of eq. (14)-(16) (jaxvs.reference_rates on the law's Observation, not
    the scalar-form stages the loop runs); the run goes 3 s without failure, IBVS has no
    state and its estimate stays theta^(0)."""
    from jaxvs.control import observe
    from jaxvs.model.features import project_points, reconstruct_mean

    sc = baselines.ibvs(three_link(duration=3.0))
    P = closed_loop.derive(sc)
    x = closed_loop.initial_state(P, sc)
    assert x.controller == ()
    x = x.replace(dq=(0.1, -0.2, 0.3))
    _, out = closed_loop.rhs(P, x, 0.0)
    am, t = P.arm, 0.0
    tr = am.trig(x.q)
    p = am.tip(tr)
    xis = project_points(P.kc, tr, p, closed_loop.object_position(P, t), P.points, am.project)
    s_meas = reconstruct_mean(P.kc_hat, tr, p, xis, P.points, am.reconstruct)
    _, f_img = closed_loop.sense_obstacle(P, tr, p)
    ddz, ddxo = closed_loop.filter_accels(P, x, s_meas, f_img)
    obs = observe(closed_loop.reading(P, t, x.q, x.dq, tr, xis, x, ddxo, ddz, f_img))
    dqr, _ = jaxvs.reference_rates(obs, sc.controller.Lambda)
    q = np.asarray(sc.q0)
    g = np.asarray(arm.regressor(sc.plant, q, np.zeros(3), np.zeros(3), np.zeros(3))) @ np.asarray(
        sc.controller.theta_hat0)
    want = np.asarray(sc.controller.K) @ (np.array(dqr) - np.array(x.dq)) + g
    np.testing.assert_allclose(np.array(out.tau), want, rtol=1e-12, atol=1e-10)
    r = jaxvs.simulate(sc, save_every=500)
    assert int(r.metrics.status) == 0
    assert r.final.controller == () and r.theta_hat.shape == (7, 9)
    np.testing.assert_array_equal(np.asarray(r.theta_hat),
                                  np.broadcast_to(sc.controller.theta_hat0, (7, 9)))


@pytest.mark.slow
def test_three_link_digital_loop_with_hardware():
    """A 1 kHz digital controller on the three-link arm with every effect of §11: frames every
    tick with noise and quantisation, a field of view, torque limits, friction and a payload
    step. The applied torque never exceeds its limit (max_tau <= tau_max, the clip of
    actuator.saturate_terms); the payload step gives the true plant theta_after_step from the
    first plant step at or after payload_time (plant_step). A view too small for the two
    points (±58 px for half a width of 50 px) fails the run at t = 0 with OUT_OF_VIEW: every
    point of a pattern must be in view."""
    tau_max = np.array([150.0, 60.0, 30.0])
    sc = three_link(duration=1.0, control_period=1e-3, hardware=True,
                    sensor=jaxvs.Sensor(pixel_noise=0.3, quantize=1.0,
                                        image_size=np.array([640.0, 480.0])),
                    actuator=jaxvs.Actuator(tau_max=tau_max))
    sc = sc.replace(plant=sc.plant.replace(friction_viscous=np.array([0.5, 0.2, 0.1]),
                                           friction_coulomb=np.array([1.0, 0.5, 0.2]),
                                           payload_step=0.3, payload_time=0.5))
    r = jaxvs.simulate(sc, save_every=10, key=jax.random.key(0))
    assert int(r.metrics.status) == 0
    assert np.all(np.abs(np.asarray(r.tau)) <= tau_max + 1e-12)
    P = closed_loop.derive(sc)
    after = closed_loop.plant_step(P, 0.5).theta
    np.testing.assert_allclose(np.array(after), np.asarray(arm.theta_after_step(sc.plant)))
    np.testing.assert_allclose(np.array(closed_loop.plant_step(P, 0.499).theta),
                               np.asarray(arm.theta_from_arm(sc.plant)))
    small = sc.replace(sensor=sc.sensor.replace(image_size=np.array([100.0, 100.0])))
    rs = jaxvs.simulate(small, save_every=0, key=jax.random.key(0))
    assert int(rs.metrics.status) == int(jaxvs.Status.OUT_OF_VIEW)
    assert float(rs.metrics.t_fail) == 0.0


@pytest.mark.slow
def test_one_point_pattern_in_the_digital_loop_is_the_single_point_loop():
    """A pattern of one point at the object with xi_d = 0 runs the least-squares law, which
    is the square law when m = 1 (docs/model.md §10); in the digital loop (now open to
    patterns) it equals the paper's single-point digital run to rounding (SAME_LOOP)."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=2.0, control_period=1e-3,
                              sensor=jaxvs.Sensor(frame_rate=250.0, latency=0.004))
    one = sc.replace(pattern=jaxvs.Pattern(offsets=np.zeros((1, 2)), xi_d=np.zeros((1, 2)), m=1))
    ra, rb = jaxvs.simulate(sc, save_every=50), jaxvs.simulate(one, save_every=50)
    assert int(ra.metrics.status) == int(rb.metrics.status) == 0
    np.testing.assert_allclose(np.asarray(rb.final.flat()), np.asarray(ra.final.flat()),
                               rtol=SAME_LOOP, atol=SAME_LOOP)
    np.testing.assert_allclose(np.abs(np.asarray(rb.xi_err)), np.abs(np.asarray(ra.xi_err)),
                               atol=SAME_LOOP * 200)


# --- refusals ----------------------------------------------------------------------------------

def _four_links():
    a = arm.planar_arm(l=[0.3, 0.3, 0.2, 0.2], m=[5.0, 4.0, 3.0, 2.0],
                       lc=[0.1, 0.1, 0.1, 0.1], I=[0.1, 0.1, 0.1, 0.1])
    return jaxvs.Scenario(plant=a, q0=np.full(4, 0.5), dq0=np.zeros(4),
                          controller=jaxvs.AdaptiveLaw(K=100 * np.eye(4), Gamma=np.eye(12),
                                                       L=np.eye(12), theta_hat0=np.ones(12)))


SC3 = jaxvs.three_link_scenario()
REFUSALS = [
    (_four_links(), r"plant\.l has n = 4 links: a planar arm of more than 3 links is redundant "
                    r"for a planar camera pose"),
    (SC3.replace(pattern=None), r"pattern: a three-link arm needs m >= 2 feature points.*got "
                                r"none.*cannot have full column rank"),
    (SC3.replace(pattern=features.centred_pattern(SC3, [[0.0, 0.0]])),
     r"pattern: a three-link arm needs m >= 2 feature points.*got m = 1"),
    (SC3.replace(pattern=features.centred_pattern(SC3, [[0.03, 0.0], [0.03, 0.0]])),
     r"pattern\.offsets must not all coincide"),
    (SC3.replace(controller=SC3.controller.replace(K=100 * np.eye(2))),
     r"controller\.K must have shape \(3, 3\).*n = 3 links"),
    (SC3.replace(controller=SC3.controller.replace(Gamma=np.eye(7))),
     r"controller\.Gamma must have shape \(9, 9\).*3n = 9 parameters"),
    (SC3.replace(controller=SC3.controller.replace(L=np.eye(6))),
     r"controller\.L must have shape \(9, 9\)"),
    (SC3.replace(controller=SC3.controller.replace(theta_hat0=np.ones(7))),
     r"controller\.theta_hat0 must have shape \(9,\)"),
    (SC3.replace(q0=np.array([0.8, 0.9])), r"q0 must have shape \(3,\)"),
    (SC3.replace(dq0=np.zeros(2)), r"dq0 must have shape \(3,\)"),
    (SC3.replace(actuator=jaxvs.Actuator(tau_max=np.array([100.0, 50.0]))),
     r"actuator\.tau_max must have shape \(3,\)"),
    (SC3.replace(plant=SC3.plant.replace(friction_viscous=np.zeros(2))),
     r"plant\.friction_viscous must have n = 3 entries"),
    (SC3.replace(plant=SC3.plant.replace(m=np.array([23.9, -6.0, 2.5]))),
     r"plant\.m must be finite and > 0"),
    (SC3.replace(q0=np.array([0.8, 0.0, 0.5])), r"q0 starts at a singular image Jacobian"),
    (SC3.replace(plant=SC3.plant.replace(friction_coulomb=np.ones(3))),
     r"plant\.friction_coulomb needs Scenario\.hardware=True"),
]


@pytest.mark.parametrize("scenario,pattern", REFUSALS)
def test_refusals_name_the_field_before_compiling(scenario, pattern):
    before = rollout.TRACE_COUNT[0]
    with pytest.raises(ScenarioError, match=pattern):
        jaxvs.simulate(scenario)
    with pytest.raises(ScenarioError, match=pattern):
        jaxvs.validate(scenario)
    assert rollout.TRACE_COUNT[0] == before


@pytest.mark.slow
def test_invalid_values_under_vmap_give_a_status_code():
    """Under vmap a bad arm value cannot raise: that run starts failed (INVALID_INPUT), the
    others run."""
    sc = three_link(duration=0.05)
    m = np.array([[23.9, 6.0, 2.5], [23.9, -6.0, 2.5]])
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (2,) + np.shape(a)),
                                   sc)
    batch = batch.replace(plant=batch.plant.replace(m=jnp.asarray(m)))
    st = jax.jit(jax.vmap(lambda s: jaxvs.simulate(s, save_every=0).metrics.status))(batch)
    assert st.tolist() == [0, int(jaxvs.Status.INVALID_INPUT)]


# --- batches, gradients, shapes ---------------------------------------------------------------

@pytest.mark.slow
def test_vmap_of_three_link_runs_equals_single_runs():
    """jit(vmap) over plant.m[2] and controller.K[1, 1] equals the single runs (BATCH_RTOL)."""
    sc = three_link(duration=0.3)
    ms, ks = [2.5, 3.0, 2.0], [100.0, 80.0, 120.0]
    runs = [sc.replace(plant=sc.plant.replace(m=np.array([23.9, 6.0, mi])),
                       controller=sc.controller.replace(K=np.diag([100.0, ki, 100.0])))
            for mi, ki in zip(ms, ks)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *runs)
    out = jax.jit(jax.vmap(lambda s: jaxvs.simulate(s, save_every=0)))(batch)
    for i, s in enumerate(runs):
        one = jaxvs.simulate(s, save_every=0)
        np.testing.assert_allclose(np.asarray(out.final.flat())[i], np.asarray(one.final.flat()),
                                   rtol=BATCH_RTOL, atol=BATCH_RTOL)
        np.testing.assert_allclose(float(out.metrics.ise[i]), float(one.metrics.ise),
                                   rtol=BATCH_RTOL)


@pytest.mark.slow
def test_gradient_through_a_three_link_run_matches_a_central_difference():
    """d ISE / d (log K diagonal, m_3) over 0.2 s (before any obstacle contact: the field is
    smooth) by reverse mode, against central differences (FD_RTOL)."""
    sc = three_link(duration=0.2)

    def ise(x):
        s = sc.replace(controller=sc.controller.replace(K=jnp.diag(jnp.exp(x[:3]))),
                       plant=sc.plant.replace(m=jnp.concatenate([jnp.asarray(sc.plant.m[:2]),
                                                                 x[3:]])))
        return jaxvs.simulate(s, save_every=0).metrics.ise

    x0 = jnp.array([np.log(100.0)] * 3 + [2.5])
    g = np.asarray(jax.jit(jax.grad(ise))(x0))
    f = jax.jit(ise)
    fd = []
    for i in range(4):
        h = 1e-5 * max(1.0, abs(float(x0[i])))
        e = jnp.zeros(4).at[i].set(h)
        fd.append((float(f(x0 + e)) - float(f(x0 - e))) / (2 * h))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(fd).max())


def test_field_shapes_address_every_leaf_of_the_arm():
    """field_shapes gives each leaf's one-run shape (the leaves of the default three-link
    scenario have them), n-sized for the arm's leaves; the paper's arm keeps FIELD_SHAPES;
    scenario_to_dict records the arm's leaves."""
    sc = jaxvs.three_link_scenario()
    shapes = field_shapes(sc)
    for name, v in jaxvs.sim.scenario._field_values(sc):
        assert shapes[name] == np.shape(v), name
    assert shapes["plant.m"] == (3,) and shapes["controller.K"] == (3, 3)
    assert shapes["controller.Gamma"] == (9, 9) and shapes["pattern.offsets"] == (2, 2)
    assert "plant.m1" not in shapes and shapes["plant.gravity"] == ()
    paper = jaxvs.paper_scenario()
    assert field_shapes(paper) == jaxvs.sim.scenario.FIELD_SHAPES
    d = scenario_to_dict(sc)
    assert d["plant.m"] == [23.9, 6.0, 2.5] and len(d["controller.Gamma"]) == 9


# --- Section 5 --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def three_link_analysis():
    sc = three_link(duration=1.0)
    r = jaxvs.simulate(sc, save_every=2)
    return sc, r, theory.analyze(r, sc)


@pytest.mark.slow
def test_identity_eq21_along_a_three_link_run(three_link_analysis):
    """Eq. (21), H nu'' = -(K + C) nu' + Y theta~ - eps, with nu'' the jvp of the law's qr'
    along the true state derivative, holds to rounding (measured 9e-15 of the largest term;
    tolerance 1e-11, as tests/test_theory.py for the paper's arm); V' equals eq. (24); with an
    exact camera eps = eps_paper + eps_rotation (both jvps of the law)."""
    sc, r, a = three_link_analysis
    tr = a.trace
    n = lambda v: np.linalg.norm(np.asarray(v), axis=-1)  # noqa: E731
    scale = max(n(tr.KC_nu).max(), n(tr.Y_theta).max())
    assert np.all(np.asarray(tr.valid)) and tr.H.shape[-2:] == (3, 3)
    assert n(tr.residual).max() < 1e-11 * scale
    dV, dV24 = np.asarray(tr.dV), np.asarray(tr.dV_eq24)
    assert np.abs(dV - dV24).max() < 1e-11 * np.abs(dV).max()
    gap = np.asarray(tr.eps - tr.eps_paper - tr.eps_rotation)
    assert np.abs(gap).max() < 1e-10 * n(tr.eps).max()
    # the rebuilt law is the loop's: its torque is rhs's
    P = closed_loop.derive(sc)
    for i in (0, 250, 500):
        x = jax.tree_util.tree_map(lambda v: v[i], r.states()).unstacked()
        dqr, ddqr, _ = theory.reference_at(P, x, r.t[i])
        tau, _, _ = jaxvs.controller.arm_torque_terms(P.law.K, P.arm.l, P.arm.g,
                                                      arm.arm_trig(x.q), x.dq, dqr, ddqr,
                                                      x.theta_hat)
        np.testing.assert_allclose(np.array(tau), np.array(closed_loop.rhs(P, x, r.t[i])[1].tau),
                                   rtol=1e-12, atol=1e-10)


@pytest.mark.slow
def test_section5_constants_of_the_three_link_arm(three_link_analysis):
    """beta_1 = ½ sup_q sigma_max(H) (inertia.inertia_extremes) bounds ½ lambda_max(H) at 2000
    random poses and is attained within 1e-9 at its q_max; lam_H likewise from below; the
    gain constants as eq. (26)-(29) with K = 100 I, Gamma = 0.9 I, L = 0.00025 I."""
    sc, _, a = three_link_analysis
    c = a.constants
    rng = np.random.default_rng(5)
    q = np.concatenate([np.zeros((2000, 1)), rng.uniform(-np.pi, np.pi, (2000, 2))], -1)
    ev = np.linalg.eigvalsh(np.asarray(arm.inertia(sc.plant, q)))
    assert ev[:, -1].max() <= 2 * float(c.beta_1) * (1 + 1e-12)
    assert ev[:, 0].min() >= float(c.lam_H) * (1 - 1e-12)
    ext = inertia.inertia_extremes(arm.theta_from_arm(sc.plant), sc.plant.l)
    H = np.asarray(arm.inertia(sc.plant, np.asarray(ext.q_max)))
    np.testing.assert_allclose(np.linalg.eigvalsh(H)[-1], 2 * float(c.beta_1), rtol=1e-9)
    np.testing.assert_allclose(float(c.mu_K), 100.0)
    np.testing.assert_allclose(float(c.mu), 0.00025 / 0.9, rtol=1e-12)
    np.testing.assert_allclose(float(c.beta_2), 0.5 / 0.9, rtol=1e-12)
    s = a.summary
    assert np.isnan(float(s.e_bound))  # more image errors than joints: no Prop. 5.1 (c)
    assert float(s.frac_violated) == 0.0
