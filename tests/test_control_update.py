"""How a digital controller's states advance over a tick, its quantised start, the payload
step's timing and a lost frame's timing (docs/model.md §11)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.model import adaptation, camera, controller, dynamics, impedance, kinematics, target

FORMS = ("rk4", "rk4_held", "euler")


def _digital(**kw):
    """The paper scenario with a 2 ms controller over 2 plant steps, float64, attractive force
    (so that F_img is not zero at the start)."""
    return jaxvs.paper_scenario(**{"dtype": "float64", "duration": 2e-3, "control_period": 2e-3,
                                   "force_mode": "attractive", **kw})


def _controller_derivative(sc, q, dq, xi, s_meas, f_img):
    """The controller's equations written from docs/model.md §4–§7 with the public vector
    functions: ``D(c) -> (dc, tau, u)`` for ``c = (z, dz, xi_o, dxi_o, theta_hat)`` at the
    tick's held joints ``q, dq``, frame image ``xi``, reconstruction ``s_meas`` and ``F_img``;
    ``u = Gamma Y^T nu'`` is the adaptation input."""
    g, law, pl, cm = sc.gains, sc.controller, sc.plant, sc.camera_model

    def D(c):
        z, dz, xo, dxo, th = c
        ddz = g.b0 * (s_meas - z) - g.b1 * dz                                    # eq. (13)
        ddxo = (-f_img - g.Bb * dxo - g.Kk * xo) / g.Mm                          # eq. (10)
        dqr, ddqr = controller.reference_rates(law, pl, cm, q, dq, xi, xo, dxo, ddxo, dz, ddz)
        tau = controller.torque(law, pl, q, dq, dqr, ddqr, th)                   # eq. (15)
        dth = adaptation.adaptation_rate(law, pl, q, dq, dqr, ddqr, th)          # eq. (18)
        Y = dynamics.regressor(pl, q, dq, ddqr, dqr)
        u = jnp.asarray(law.Gamma) @ (Y.T @ (dqr - dq))
        return (dz, ddz, dxo, ddxo, dth), tau, u

    return D


def _by_hand(sc, form):
    """One tick of the digital loop from the scenario's start, from the equations: the
    controller's states by ``form``, the plant by RK4 substeps under the held torque."""
    q, dq = jnp.asarray(sc.q0), jnp.asarray(sc.dq0)
    s0 = target.position(sc.path, 0.0)
    xi = camera.project(sc.plant, sc.camera, q, s0)                  # the frame of t = 0
    s_meas = camera.reconstruct_object(sc.plant, sc.camera_model, q, xi)
    p = kinematics.end_effector(sc.plant, q)
    f = impedance.fictitious_force(sc.obstacle, sc.force_mode, p)
    f_img = camera.object_jacobian(sc.camera_model, q) @ f           # F_img = J_o F
    D = _controller_derivative(sc, q, dq, xi, s_meas, f_img)
    c0 = (s_meas, jnp.zeros(2), jnp.zeros(2), jnp.zeros(2),
          jnp.asarray(sc.controller.theta_hat0))
    h = sc.control_period
    add = lambda c, k, a: tuple(x + a * y for x, y in zip(c, k))  # noqa: E731
    k1, tau, u = D(c0)
    if form == "euler":
        c1 = add(c0, k1, h)
    else:
        if form == "rk4_held":   # only -L theta_hat and the filters evolve inside the step
            def D(c, D=D):
                z, dz, xo, dxo, th = c
                ddz = sc.gains.b0 * (s_meas - z) - sc.gains.b1 * dz
                ddxo = (-f_img - sc.gains.Bb * dxo - sc.gains.Kk * xo) / sc.gains.Mm
                return (dz, ddz, dxo, ddxo, u - jnp.asarray(sc.controller.L) @ th), None, None
            k1 = D(c0)[0]
        k2 = D(add(c0, k1, h / 2))[0]
        k3 = D(add(c0, k2, h / 2))[0]
        k4 = D(add(c0, k3, h))[0]
        c1 = tuple(x + h / 6 * (a + 2 * b + 2 * c + d)
                   for x, a, b, c, d in zip(c0, k1, k2, k3, k4))
    y = (q, dq)
    for _ in range(sc.substeps):
        fy = lambda y: (y[1], dynamics.forward_dynamics(sc.plant, y[0], y[1], tau))  # noqa
        a = fy(y)
        b = fy(add(y, a, sc.dt / 2))
        c = fy(add(y, b, sc.dt / 2))
        d = fy(add(y, c, sc.dt))
        y = tuple(x + sc.dt / 6 * (k1_ + 2 * k2_ + 2 * k3_ + k4_)
                  for x, k1_, k2_, k3_, k4_ in zip(y, a, b, c, d))
    return y, c1, tau


@pytest.mark.slow
@pytest.mark.parametrize("form", FORMS)
def test_one_tick_equals_the_equations_by_hand(form):
    """The final state after one 2 ms tick (2 plant substeps) equals the form's step written
    from the equations with the public stage functions (float64; 1e-11 relative: the two
    evaluate the same expressions in another order). The three forms differ at first order
    in Tc, so the comparison tells them apart."""
    sc = _digital(control_update=form)
    r = jaxvs.simulate(sc, save_every=1)
    assert int(r.metrics.status) == 0
    (q, dq), (z, dz, xo, dxo, th), tau = _by_hand(sc, form)
    f = r.final
    for got, want in [(f.q, q), (f.dq, dq), (f.z, z), (f.dz, dz), (f.xi_o, xo), (f.dxi_o, dxo),
                      (f.theta_hat, th)]:
        np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11 * np.abs(want).max())
    np.testing.assert_allclose(r.tau[0], tau, rtol=1e-11)
    others = [o for o in FORMS if o != form]
    for o in others:  # the forms give different estimates after one tick
        (_, _), (_, _, _, _, th_o), _ = _by_hand(sc, o)
        assert np.abs(np.asarray(th_o) - np.asarray(f.theta_hat)).max() > 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("form", FORMS)
def test_each_form_converges_to_the_continuous_loop_at_first_order(form):
    """Tc = dt with a frame every tick: the largest difference of the image error from the
    continuous loop's at the same dt (over 2 s, sampled every 20 ms) falls at first order in
    each form, the zero-order hold and the tick update being first-order errors. Orders
    between 0.7 and 1.4; observed (dt = 1, 0.5, 0.25 ms): rk4 4.55, 2.15, 1.06 px (orders
    1.08, 1.02), rk4_held 3.67, 1.81, 1.03 px (1.02, 0.82), euler 0.95, 0.43, 0.20 px (1.15,
    1.07). (The final joint angles of rk4_held are not yet asymptotic at these steps.)"""
    err = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        base = jaxvs.paper_scenario(dtype="float64", duration=2.0, dt=dt)
        every = int(round(0.02 / dt))
        d = jaxvs.simulate(base.replace(control_period=dt, control_update=form),
                           save_every=every)
        c = jaxvs.simulate(base, save_every=every)
        assert int(d.metrics.status) == 0
        err.append(np.abs(np.asarray(d.xi_err) - np.asarray(c.xi_err)).max())
    orders = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    assert np.all((orders > 0.7) & (orders < 1.4)), (err, orders)


def test_control_update_is_validated_with_its_values_named():
    """An unknown string is refused when the scenario is built (strings become
    jaxvs.ControlUpdate kinds there); a value that is no string at validation."""
    with pytest.raises(jaxvs.ScenarioError, match=r"control_update must be one of \('rk4', "
                                                  r"'rk4_held', 'euler'\)"):
        jaxvs.validate(jaxvs.paper_scenario(control_period=1e-3).replace(
            control_update="heun"))
    with pytest.raises(jaxvs.ScenarioError, match=r"control_update is static: one of \('rk4', "
                                                  r"'rk4_held', 'euler'\)"):
        jaxvs.validate(jaxvs.paper_scenario(control_period=1e-3).replace(control_update=1))


def test_euler_form_checks_the_filter_poles_in_eulers_region():
    """The controller's filters step once per tick: with the Euler form their poles must lie in
    Euler's stability region (|1 + Tc p| <= 1), smaller than RK4's. At Tc = 12 ms the paper's
    -200 rad/s filter is inside RK4's region (Tc |p| = 2.4 < 2.785) but outside Euler's."""
    sc = jaxvs.paper_scenario(control_period=12e-3, duration=1.2)
    jaxvs.validate(sc)
    with pytest.raises(jaxvs.ScenarioError, match="euler stability region"):
        jaxvs.validate(sc.replace(control_update="euler"))


@pytest.mark.slow
@pytest.mark.parametrize("period", [0.0, 1e-3])
def test_velocity_filter_starts_from_the_first_frame_as_delivered(period):
    """With noise and quantisation, z(0) is the object reconstructed from the t = 0 frame as
    the controller receives it: the true image plus the noise of frame (or step) 0, rounded
    to whole pixels (half away from zero)."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=2e-3, control_period=period,
                              hardware=True,
                              sensor=jaxvs.Sensor(pixel_noise=0.7, quantize=1.0))
    key = jax.random.key(3)
    r = jaxvs.simulate(sc, save_every=1, key=key)
    q0 = jnp.asarray(sc.q0)
    xi = camera.project(sc.plant, sc.camera, q0, target.position(sc.path, 0.0))
    w = jax.random.normal(jax.random.fold_in(key, 0), (2,), jnp.float64) * 0.7
    delivered = jaxvs.model.sensor.round_half_away(xi + w)
    want = camera.reconstruct_object(sc.plant, sc.camera_model, q0, delivered)
    np.testing.assert_allclose(r.z[0], want, rtol=0, atol=1e-14)
    unrounded = camera.reconstruct_object(sc.plant, sc.camera_model, q0, xi + w)
    assert np.abs(np.asarray(want - unrounded)).max() > 1e-5   # the rounding is seen


@pytest.mark.slow
@pytest.mark.parametrize("period", [0.0, 2e-3])
def test_payload_step_acts_from_the_first_plant_step_that_starts_at_or_after_it(period):
    """The tip mass is added on every plant step whose start is >= payload_time, never inside
    an RK4 step: a payload_time anywhere in (4 ms, 5 ms] gives the same run as 5 ms, and the
    state at 5 ms is the one without any payload (float64, 1 ms steps; with a 2 ms
    controller the 5 ms step is a tick's second substep)."""
    def run(t_p, step=0.8):
        plant = jaxvs.Plant(payload_step=step, payload_time=t_p)
        sc = jaxvs.paper_scenario(dtype="float64", duration=0.01, control_period=period,
                                  hardware=True, plant=plant)
        return jaxvs.simulate(sc, save_every=1)

    at = run(5e-3)
    for t_p in (4.5e-3, 4.0001e-3):
        b = run(t_p)
        np.testing.assert_array_equal(b.q, at.q)
        np.testing.assert_array_equal(b.final.dq, at.final.dq)
    none = run(5e-3, step=0.0)
    k5 = 5 if period == 0 else 2   # the sample at t = 5 ms (period 0) or 4 ms (ticks of 2 ms)
    np.testing.assert_array_equal(at.q[:k5 + 1], none.q[:k5 + 1])
    assert np.abs(np.asarray(at.final.q - none.final.q)).max() > 1e-9
    later = run(5.5e-3)
    assert np.abs(np.asarray(later.final.q - at.final.q)).max() > 1e-12


@pytest.mark.slow
def test_a_lost_frame_fails_the_run_at_its_capture_time():
    """Under the realistic preset without noise the frame taken at 2.06 s shows the object
    outside the 640 x 480 image; with 20 ms latency it would arrive at 2.08 s. A run of
    2.07 s fails at 2.06 s (the frame is checked when it is taken, also in the run's last
    latency seconds), its state is frozen at 2.06 s and its metrics cover [0, 2.06 s]
    (the left-rectangle sum of the saved true errors of the plant steps before 2.06 s: the
    step that starts at 2.06 s is not counted)."""
    sc = jaxvs.realistic_scenario(dtype="float64", duration=2.07)
    sc = sc.replace(sensor=sc.sensor.replace(pixel_noise=0.0))
    r = jaxvs.simulate(sc, save_every=1)
    m = r.metrics
    assert int(m.status) == int(jaxvs.Status.OUT_OF_VIEW)
    np.testing.assert_allclose(float(m.t_fail), 2.06, rtol=0, atol=1e-12)
    k = 2060
    np.testing.assert_allclose(r.t[k], 2.06, atol=1e-12)
    np.testing.assert_array_equal(r.final.q, r.q[k])
    np.testing.assert_array_equal(r.final.theta_hat, r.theta_hat[k])
    assert np.all(np.isnan(np.asarray(r.q[k + 1:])))
    e2 = np.sum(np.asarray(r.xi_err[:k]) ** 2, -1)
    np.testing.assert_allclose(float(m.ise), e2.sum() * sc.dt, rtol=1e-12)
