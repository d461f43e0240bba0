"""A digital controller, a real camera and real motors (docs/model.md §11)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.model import dynamics, sensor
from jaxvs.sim import closed_loop, rollout


def _sc(**kw):
    return jaxvs.paper_scenario(**{"dtype": "float64", "duration": 0.5, **kw})


def test_realistic_preset():
    sc = jaxvs.realistic_scenario()
    assert sc.control_period == 1e-3 and sc.hardware
    assert float(sc.sensor.frame_rate) == 50.0 and float(sc.sensor.latency) == 0.02
    np.testing.assert_array_equal(sc.actuator.tau_max, [250.0, 100.0])
    np.testing.assert_array_equal(sc.plant.friction_coulomb, [1.0, 0.5])


@pytest.mark.slow
def test_frame_rate_of_the_tick_rate_is_no_hold():
    sc = _sc(control_period=5e-3)
    a = jaxvs.simulate(sc, save_every=10)
    b = jaxvs.simulate(sc.replace(sensor=jaxvs.Sensor(frame_rate=200.0)), save_every=10)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    # A slower camera does change the run.
    c = jaxvs.simulate(sc.replace(sensor=jaxvs.Sensor(frame_rate=50.0)), save_every=0)
    assert float(c.metrics.ise) != float(a.metrics.ise)


@pytest.mark.slow
@pytest.mark.parametrize("period", [0.0, 1e-3])
def test_zero_noise_equals_no_noise(period):
    sc = _sc(control_period=period)
    a = jaxvs.simulate(sc, save_every=0)
    b = jaxvs.simulate(sc, save_every=0, key=jax.random.key(5))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_same_key_same_noisy_run_in_batches_of_1_and_1000():
    """Noise is drawn per frame from fold_in(key, frame): a run does not depend on its batch
    (float64; the batched program may round differently: 1e-12 relative)."""
    sc = jaxvs.realistic_scenario(dtype="float64", duration=0.2)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(1000))
    batch = jax.tree_util.tree_map(lambda a: np.broadcast_to(np.asarray(a, np.float64),
                                                             (1000, *np.shape(a))), sc)
    m = jax.jit(jax.vmap(lambda s, k: jaxvs.simulate(s, save_every=0, key=k).metrics))(
        batch, keys)
    assert np.unique(np.asarray(m.ise)).size > 900   # different noise per run
    for i in (0, 17, 999):
        one = jaxvs.simulate(sc, save_every=0, key=keys[i]).metrics
        np.testing.assert_allclose(m.ise[i], one.ise, rtol=1e-12)
        np.testing.assert_allclose(m.max_tau[i], one.max_tau, rtol=1e-12)


@pytest.mark.slow
def test_applied_torque_never_exceeds_the_limit():
    lim = np.array([120.0, 40.0])  # the paper's start-up peak is 670 N m
    sc = _sc(hardware=True, actuator=jaxvs.Actuator(tau_max=lim))
    r = jaxvs.simulate(sc, save_every=1)
    tau = np.abs(np.asarray(r.tau))
    assert np.all(tau <= lim + 1e-12) and np.any(tau[:, 0] >= lim[0] - 1e-9)
    assert float(r.metrics.max_tau) <= lim.max()
    d = jaxvs.simulate(sc.replace(control_period=1e-3), save_every=1)
    assert np.all(np.abs(np.asarray(d.tau)) <= lim + 1e-12)


@pytest.mark.slow
def test_object_out_of_view_is_flagged_with_its_capture_time():
    """With the paper's gains under the realistic preset the 50 Hz, 20 ms camera loses the
    object: status OUT_OF_VIEW at a frame capture time (a multiple of 20 ms)."""
    sc = jaxvs.realistic_scenario(dtype="float64", duration=3.0)
    m = jaxvs.simulate(sc, save_every=0, key=jax.random.key(0)).metrics
    assert int(m.status) & int(jaxvs.Status.OUT_OF_VIEW)
    t = float(m.t_fail)
    assert 0 < t < 3.0 and abs(t / 0.02 - round(t / 0.02)) < 1e-9
    # Unbounded image: no such failure at that time.
    wide = sc.replace(sensor=sc.sensor.replace(image_size=np.array([np.inf, np.inf])))
    m2 = jaxvs.simulate(wide, save_every=0, key=jax.random.key(0)).metrics
    assert not int(m2.status) & int(jaxvs.Status.OUT_OF_VIEW)
    # In the continuous loop a 100 px wide image loses the 116 px start at once.
    small = _sc(hardware=True, sensor=jaxvs.Sensor(image_size=np.array([100.0, 100.0])))
    m3 = jaxvs.simulate(small, save_every=0).metrics
    assert int(m3.status) == int(jaxvs.Status.OUT_OF_VIEW) and float(m3.t_fail) == 0.0


# A desired image xi_d = (-150, 0) px drives the image from x1 = 75 px out of a 200 px wide
# view at about 0.11 s; the path passes inside the zone of r = 0.12 m (a zone penalty).
LOSE_VIEW = dict(dtype="float64", duration=0.12, hardware=True, xi_d=np.array([-150.0, 0.0]),
                 obstacle=jaxvs.Obstacle(r=0.12),
                 sensor=jaxvs.Sensor(image_size=np.array([200.0, 400.0])))


@pytest.mark.slow
def test_out_of_view_metrics_cover_up_to_the_capture_time():
    """On an out-of-view failure at t_j the metrics cover [0, t_j] (docs/model.md §11): the
    integrals are the left-rectangle sums over the plant steps of [0, t_j), without the step
    that starts at t_j; the maxima and minima include the state at t_j, where the state is
    frozen. The continuous loop, against the saved true errors, torques and clearances."""
    sc = jaxvs.paper_scenario(**LOSE_VIEW)
    r = jaxvs.simulate(sc, save_every=1)
    m = r.metrics
    assert int(m.status) == int(jaxvs.Status.OUT_OF_VIEW)
    k = int(round(float(m.t_fail) / sc.dt))
    assert 50 < k < 120 and np.isnan(np.asarray(r.q[k + 1])).all()
    np.testing.assert_array_equal(r.final.q, r.q[k])
    e2 = np.sum(np.asarray(r.xi_err) ** 2, -1)
    tau2 = np.sum(np.asarray(r.tau) ** 2, -1)
    intr = np.maximum(0.12 - np.asarray(r.clearance), 0.0) ** 2
    assert intr[:k].sum() > 0
    for name, v in (("ise", e2), ("effort", tau2), ("zone_penalty", intr)):
        np.testing.assert_allclose(float(getattr(m, name)), v[:k].sum() * sc.dt, rtol=1e-12,
                                   err_msg=name)
    np.testing.assert_allclose(float(m.min_clearance), np.min(np.asarray(r.clearance[:k + 1])),
                               rtol=1e-12)
    np.testing.assert_allclose(float(m.max_tau), np.abs(np.asarray(r.tau[:k + 1])).max(),
                               rtol=1e-12)


@pytest.mark.slow
def test_out_of_view_metrics_of_a_digital_loop_leave_out_the_failing_tick():
    """The same rule with a digital controller (2 ms ticks of two plant steps, a frame every
    second tick): no plant step of the tick that takes the lost frame is counted, so the run
    has the metrics and the final state of a run that stops at t_j."""
    dig = dict(LOSE_VIEW, control_period=2e-3,
               sensor=LOSE_VIEW["sensor"].replace(frame_rate=250.0))
    a = jaxvs.simulate(jaxvs.paper_scenario(**dig), save_every=0)
    assert int(a.metrics.status) == int(jaxvs.Status.OUT_OF_VIEW)
    ticks = int(round(float(a.metrics.t_fail) / 2e-3))
    assert ticks % 2 == 0 and 25 < ticks < 60   # a capture tick
    b = jaxvs.simulate(jaxvs.paper_scenario(**dict(dig, duration=ticks * 2e-3)), save_every=0)
    assert int(b.metrics.status) == 0 and float(b.metrics.zone_penalty) > 0
    np.testing.assert_allclose(np.asarray(a.final.flat()), np.asarray(b.final.flat()),
                               rtol=1e-12, atol=1e-12)
    for name in ("ise", "effort", "zone_penalty", "min_clearance", "param_error"):
        np.testing.assert_allclose(float(getattr(a.metrics, name)),
                                   float(getattr(b.metrics, name)), rtol=1e-12, err_msg=name)


def test_latency_beyond_the_buffer_is_refused_before_compiling():
    before = rollout.TRACE_COUNT[0]
    sc = jaxvs.realistic_scenario()
    with pytest.raises(jaxvs.ScenarioError, match="frame_buffer"):
        jaxvs.simulate(sc.replace(sensor=sc.sensor.replace(latency=0.1)))
    with pytest.raises(jaxvs.ScenarioError, match="whole multiple of control_period"):
        jaxvs.simulate(sc.replace(sensor=sc.sensor.replace(latency=0.0205)))
    with pytest.raises(jaxvs.ScenarioError, match="need a digital controller"):
        jaxvs.simulate(jaxvs.paper_scenario().replace(sensor=jaxvs.Sensor(frame_rate=50.0)))
    with pytest.raises(jaxvs.ScenarioError, match="needs Scenario.hardware=True"):
        jaxvs.simulate(jaxvs.paper_scenario().replace(
            actuator=jaxvs.Actuator(tau_max=np.array([10.0, 10.0]))))
    with pytest.raises(jaxvs.ScenarioError, match="control_period=0.0015 s must be a whole"):
        jaxvs.simulate(jaxvs.paper_scenario(control_period=1.5e-3))
    # The controller's states step by control_period: the filter poles are checked at it.
    with pytest.raises(jaxvs.ScenarioError, match="control_period=0.02 s is too large"):
        jaxvs.simulate(jaxvs.paper_scenario(control_period=0.02, duration=1.0))
    # A longer buffer admits the latency.
    jaxvs.validate(sc.replace(frame_buffer=8, sensor=sc.sensor.replace(latency=0.1)))
    assert rollout.TRACE_COUNT[0] == before


@pytest.mark.slow
def test_rounding_passes_the_gradient_straight_through():
    x = jnp.array([0.3, 2.5, -2.5, -0.7, 10.49])
    np.testing.assert_array_equal(sensor.round_half_away(x), [0.0, 3.0, -3.0, -1.0, 10.0])
    f = lambda v, on: jnp.sum(jnp.stack(sensor.quantize_terms(on, (v, 2 * v))) ** 2)  # noqa
    g_round = jax.grad(f)(x, 1.0)
    # d/dx [r(x)² + r(2x)²] with d r(x) / dx := 1 (straight through): 2 r(x) + 4 r(2x).
    r = sensor.round_half_away
    np.testing.assert_allclose(g_round, 2 * r(x) + 4 * r(2 * x))
    np.testing.assert_allclose(jax.grad(f)(x, 0.0), 2 * x + 8 * x)  # unquantised: 10 x
    # Through a whole quantised run the gradient is finite and near the unquantised one; the
    # runs themselves differ (up to 0.5 px per frame), so do their gradients: 8 % observed.
    def ise(k, q):
        s = jaxvs.realistic_scenario(dtype="float64", duration=0.1)
        s = s.replace(controller=s.controller.replace(K=jnp.diag(k)), sensor=s.sensor.replace(
            quantize=q, pixel_noise=0.0))
        return jaxvs.simulate(s, save_every=0).metrics.ise
    k = jnp.array([100.0, 100.0])
    grad = jax.jit(jax.grad(ise))  # (one compiled program for both values of q)
    gq, g0 = grad(k, 1.0), grad(k, 0.0)
    assert np.all(np.isfinite(gq))
    np.testing.assert_allclose(gq, g0, rtol=0.2)


@pytest.mark.slow
def test_friction_and_payload_step_act_on_the_true_plant_only():
    """At a state: the controller's torque and adaptation are unchanged; q'' is the plant's
    forward dynamics with tau - tau_f and, on a plant step that starts after payload_time
    (``closed_loop.plant_step``), the heavier link 2."""
    plant = jaxvs.Plant(friction_viscous=np.array([0.5, 0.2]),
                        friction_coulomb=np.array([1.0, 0.5]), payload_step=0.8,
                        payload_time=1.0)
    ideal = _sc()
    real = _sc(hardware=True, plant=plant)
    rng = np.random.default_rng(4)
    q, dq = np.radians([32.0, 47.0]), rng.normal(0, 0.4, 2)
    x = closed_loop.State(q=q, dq=dq,
                          controller=jaxvs.AdaptiveState(np.asarray(ideal.controller.theta_hat0)),
                          z=np.array([0.6, -0.4]), dz=np.array([0.1, 0.05]),
                          xi_o=np.zeros(2), dxi_o=np.zeros(2)).unstacked()
    for t in (0.5, 1.5):
        dxi, oi = closed_loop.rhs(closed_loop.derive(ideal), x, t)
        dxr, orl = closed_loop.rhs(closed_loop.plant_step(closed_loop.derive(real), t), x, t)
        np.testing.assert_array_equal(np.stack(orl.tau), np.stack(oi.tau))
        np.testing.assert_array_equal(np.stack(dxr.theta_hat), np.stack(dxi.theta_hat))
        tau = np.stack(oi.tau)
        tf = np.asarray(dynamics.friction(plant, dq))
        np.testing.assert_allclose(tf, [0.5, 0.2] * dq + [1.0, 0.5] * np.tanh(dq / 0.01))
        true = plant.replace(payload=plant.payload_step if t >= 1.0 else 0.0)
        want = dynamics.forward_dynamics(true, q, dq, tau - tf)
        np.testing.assert_allclose(np.stack(dxr.dq), want, rtol=1e-12)
    # The controller's prior stays the scenario's (not the plant's).
    np.testing.assert_array_equal(real.controller.theta_hat0, ideal.controller.theta_hat0)
