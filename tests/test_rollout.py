"""The closed loop end to end (docs/model.md §8): integration order, precision, batching,
compilation,
the paper's qualitative results, failure flags and noise keys."""

import jax
from jax.extend.core import jaxprs_in_params
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.sim import rollout


@pytest.fixture(scope="module")
def paper64():
    sc = jaxvs.paper_scenario(dtype="float64")
    return sc, jaxvs.simulate(sc, save_every=10)


@pytest.mark.slow
def test_rk4_converges_at_fourth_order():
    """Halving dt divides the error by ~16 (float64, 2 s, obstacle force off so the vector
    field is smooth; reference dt = 0.125 ms). Steps are kept small enough that the filter
    pole at -200 rad/s is resolved (dt |pole| <= 0.4): at 4 ms the observed order is 4.6."""
    base = jaxvs.paper_scenario(dtype="float64", force_mode="off", duration=2.0)
    final = {dt: np.asarray(jaxvs.State.flat(jaxvs.simulate(base.replace(dt=dt),
                                                             save_every=0).final))
             for dt in (2e-3, 1e-3, 5e-4, 1.25e-4)}
    err = [np.abs(final[dt][:4] - final[1.25e-4][:4]).max() for dt in (2e-3, 1e-3, 5e-4)]
    orders = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    assert np.all((orders > 3.7) & (orders < 4.4)), (err, orders)


@pytest.mark.slow
def test_float32_agrees_with_float64(paper64):
    """float32 rounding (~6e-8 relative) accumulated over 20 000 steps of an asymptotically
    stable loop stays far below these bounds: observed 5e-6 rad in q, 1e-3 px in the image
    error, 0.15 N m in tau (of 170); metrics agree to ~1e-5 relative."""
    sc, r64 = paper64
    r32 = jaxvs.simulate(sc.replace(dtype="float32"), save_every=10)
    assert r32.q.dtype == jnp.float32
    np.testing.assert_allclose(r32.q, r64.q, atol=1e-4)
    np.testing.assert_allclose(r32.xi_err, r64.xi_err, atol=2e-2)
    np.testing.assert_allclose(r32.tau, r64.tau, atol=1.0)
    for name in ("ise", "effort", "max_err", "min_clearance", "max_tau", "param_error"):
        np.testing.assert_allclose(getattr(r32.metrics, name), getattr(r64.metrics, name),
                                   rtol=1e-3, err_msg=name)


@pytest.mark.slow
def test_paper_qualitative_results(paper64):
    """Fig. 2–5: the image error settles into a small ball, the end effector bends around the
    obstacle's r-zone (at most 1 cm inside it; 7.1 mm observed), the estimates stay bounded."""
    sc, r = paper64
    m = r.metrics
    assert int(m.status) == 0
    assert float(m.t_fail) == np.inf
    for leaf in jax.tree_util.tree_leaves(r.replace(metrics=None)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    e = np.linalg.norm(np.asarray(r.xi_err), axis=-1)
    t = np.asarray(r.t)
    assert e[0] > 50                      # the object starts far from the image centre
    assert float(m.max_err) < 10.0        # after the 2 s transient, obstacle passes included
    assert np.median(e[t >= 2]) < 1.0
    assert e[-1] < 1.0
    assert float(m.min_clearance) > float(sc.obstacle.r) - 0.01
    theta = np.asarray(jaxvs.theta_from_plant(sc.plant))
    assert np.abs(np.asarray(r.theta_hat)).max(axis=0).max() < 10 * theta.max()
    # Without the fictitious force the arm would pass 3.5 cm from the obstacle.
    off = jaxvs.simulate(sc.replace(force_mode="off"), save_every=0)
    assert float(off.metrics.min_clearance) < 0.05
    assert float(off.metrics.max_err) < float(m.max_err)


@pytest.mark.slow
def test_trajectory_sampling(paper64):
    sc, r = paper64
    assert r.t.shape == (sc.n_steps // 10 + 1,)
    np.testing.assert_allclose(r.t, np.arange(r.t.shape[0]) * 10 * sc.dt, rtol=1e-12)
    assert r.q.shape == (r.t.shape[0], 2) and r.theta_hat.shape == (r.t.shape[0], 7)
    np.testing.assert_allclose(r.q[0], sc.q0)
    np.testing.assert_allclose(r.q[-1], r.final.q)
    np.testing.assert_allclose(r.target[0], np.asarray(sc.path.center) + [0.2, 0.0])
    none = jaxvs.simulate(sc, save_every=0)
    assert none.t.shape == (0,) and none.q.shape == (0, 2)
    np.testing.assert_allclose(none.final.q, r.final.q, rtol=1e-12)
    for name in ("ise", "max_err", "min_clearance", "max_tau"):
        np.testing.assert_allclose(getattr(none.metrics, name), getattr(r.metrics, name),
                                   rtol=1e-12)
    # A save interval that does not divide the number of steps.
    odd = jaxvs.simulate(sc.replace(duration=0.05), save_every=7)
    assert odd.t.shape == (50 // 7 + 1,)


def _short(**kw):
    return jaxvs.paper_scenario(dtype="float64", duration=1.0, **kw)


@pytest.mark.slow
def test_vmapped_batch_equals_single_runs():
    """Runs batched by vmap over several leaves agree with the same runs one at a time (to
    float64 rounding: the batched program may vectorise differently)."""
    base = _short()
    m1 = np.array([20.0, 23.9, 30.0])
    k = np.stack([s * np.eye(2) for s in (60.0, 100.0, 150.0)])
    q0 = np.radians([[30.0, 45.0], [25.0, 50.0], [35.0, 40.0]])
    batch = base.replace(plant=base.plant.replace(m1=m1), controller=base.controller.replace(K=k),
                         q0=q0)
    axes = jax.tree_util.tree_map(lambda _: None, base).replace(
        plant=jax.tree_util.tree_map(lambda _: None, base.plant).replace(m1=0),
        controller=jax.tree_util.tree_map(lambda _: None, base.controller).replace(K=0), q0=0)
    out = jax.vmap(lambda s: jaxvs.simulate(s, save_every=50), in_axes=(axes,))(batch)
    for i in range(3):
        one = jaxvs.simulate(base.replace(plant=base.plant.replace(m1=m1[i]),
                                          controller=base.controller.replace(K=k[i]),
                                          q0=q0[i]),
                             save_every=50)
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(out)):
            np.testing.assert_allclose(np.asarray(b)[i], a, rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_new_array_values_do_not_recompile():
    sc = jaxvs.paper_scenario(duration=0.1)
    jaxvs.simulate(sc, save_every=0)
    before = rollout.TRACE_COUNT[0]
    sc2 = sc.replace(plant=sc.plant.replace(m1=30.0),
                     controller=sc.controller.replace(
                         K=80 * np.eye(2), theta_hat0=np.asarray(sc.controller.theta_hat0) * 1.1))
    r = jaxvs.simulate(sc2, save_every=0)
    jax.block_until_ready(r)
    assert rollout.TRACE_COUNT[0] == before
    # segments of the whole loop or longer are one program
    jaxvs.simulate(sc, save_every=0, checkpoint_every=sc.n_steps)
    before = rollout.TRACE_COUNT[0]
    jaxvs.simulate(sc2, save_every=0, checkpoint_every=10 * sc.n_steps)
    assert rollout.TRACE_COUNT[0] == before


def _carry_of_the_loop(sc):
    """The bytes of the carry of the closed loop's scan over steps, read from the traced
    program (the scan with the most iterations), and its number of iterations."""
    jaxpr = jax.make_jaxpr(lambda s: jaxvs.simulate(s, save_every=0))(sc)
    scans = []

    def walk(jx):
        for e in jx.eqns:
            if e.primitive.name == "scan":
                carry = e.invars[e.params["num_consts"]:][:e.params["num_carry"]]
                scans.append((e.params["length"],
                              sum(v.aval.size * v.aval.dtype.itemsize for v in carry)))
            for sub in jaxprs_in_params(e.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return max(scans)


def test_loop_carry_is_the_scans_carry_and_segment_stores_it_where_it_fits():
    """``loop_carry`` against the carry of the traced program's loop (the paper's continuous
    loop in float32 and float64, a digital loop), for one run and a batch; ``segment``'s
    threshold at its boundary."""
    from jaxvs._speed.remat import SEGMENT, STORE_EVERY_STEP_MAX, segment
    from jaxvs.sim.batch import batch_scenarios

    cases = [jaxvs.paper_scenario(dtype="float32", duration=0.02),
             jaxvs.paper_scenario(dtype="float64", duration=0.02),
             jaxvs.paper_scenario(dtype="float32", duration=0.02, control_period=0.002)]
    sizes = []
    for sc in cases:
        ticks, size = rollout.loop_carry(sc)
        assert (ticks, size) == _carry_of_the_loop(sc)
        sizes.append(size)
        assert rollout.loop_carry(batch_scenarios([sc] * 3)) == (ticks, 3 * size)
    assert rollout.loop_carry(cases[2])[0] == cases[2].n_steps // cases[2].substeps == 10
    assert sizes[0] < sizes[1] < 2 * sizes[0]  # the int32 status does not double
    assert segment(100, STORE_EVERY_STEP_MAX // 100) == 100
    assert segment(100, STORE_EVERY_STEP_MAX // 100 + 1) == SEGMENT


@pytest.mark.slow
def test_checkpointing_changes_neither_values_nor_gradients():
    sc = jaxvs.paper_scenario(dtype="float64", duration=0.25)

    def loss(kdiag, ck):
        s = sc.replace(controller=sc.controller.replace(K=jnp.diag(kdiag)))
        return jaxvs.simulate(s, save_every=0, checkpoint_every=ck).metrics.ise

    k = jnp.array([100.0, 100.0])
    vg = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    v0, g0 = vg(k, 0)
    v1, g1 = vg(k, 50)
    assert np.isfinite(g0).all() and np.abs(g0).max() > 0
    np.testing.assert_allclose(v1, v0, rtol=1e-12)
    np.testing.assert_allclose(g1, g0, rtol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("control_period,checkpoint_every", [(0.0, 25), (0.002, 0)])
def test_a_failed_run_leaves_the_reverse_gradient_of_a_batch_finite(control_period,
                                                                    checkpoint_every):
    """A batch of the paper run and one that overflows in its first step (joint speeds of
    1e200 rad/s at the start, no speed limit), in the continuous loop with checkpoints and in
    the digital loop: the reverse-mode gradient of the batch's mean ISE is half the paper run's
    own (the failed run's only sample, at t = 0, does not depend on K). It was NaN: ``0 *
    inf`` in the failing step's reverse pass (``jaxvs._speed.guard``). Tolerance 1e-9 relative:
    float64, the two batches' sums differ in their last bits only."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=0.05, control_period=control_period)
    sc = sc.replace(max_joint_speed=1e300)

    def ise(logk, dq):
        s = sc.replace(controller=sc.controller.replace(K=jnp.diag(jnp.exp(logk))), dq0=dq)
        m = jaxvs.simulate(s, save_every=0, checkpoint_every=checkpoint_every).metrics
        return m.ise, m.status

    def mean_ise(logk, dq0):
        v, status = jax.vmap(ise, (None, 0))(logk, dq0)
        return jnp.mean(v), status

    grad = jax.jit(jax.grad(mean_ise, has_aux=True))  # one program for both batches
    x = jnp.log(jnp.array([100.0, 100.0]))
    g, status = grad(x, jnp.array([[0.0, 0.0], [1e200, 1e200]]))
    assert list(np.asarray(status)) == [0, rollout.NONFINITE]
    alone, status = grad(x, jnp.zeros((2, 2)))  # the paper run twice: its own gradient
    assert list(np.asarray(status)) == [0, 0] and np.abs(alone).max() > 0
    np.testing.assert_allclose(g, 0.5 * alone, rtol=1e-9)


@pytest.mark.slow
def test_diverging_run_is_flagged_and_frozen():
    """An adaptation gain 10⁴ times the paper's makes the joint speed explode at once; the run
    is flagged with its reason and time, its state stays finite, later samples are NaN, and
    in a batch it does not disturb the other run."""
    sc = _short()
    bad = sc.replace(controller=sc.controller.replace(Gamma=1e4 * np.eye(7)))
    r = jaxvs.simulate(bad, save_every=10)
    assert int(r.metrics.status) & rollout.OVERSPEED
    assert bool(r.metrics.diverged)
    assert "joint speed" in jaxvs.describe_status(int(r.metrics.status))
    assert 0 <= float(r.metrics.t_fail) < 0.1
    assert np.all(np.isfinite(np.asarray(r.final.flat())))
    assert np.isnan(np.asarray(r.q)[-1]).all()
    gam = np.stack([np.asarray(sc.controller.Gamma), 1e4 * np.eye(7)])
    axes = jax.tree_util.tree_map(lambda _: None, sc).replace(
        controller=jax.tree_util.tree_map(lambda _: None, sc.controller).replace(Gamma=0))
    both = jax.vmap(lambda s: jaxvs.simulate(s, save_every=0).metrics, in_axes=(axes,))(
        sc.replace(controller=sc.controller.replace(Gamma=gam)))
    good = jaxvs.simulate(sc, save_every=0).metrics
    np.testing.assert_array_equal(np.asarray(both.status), [0, int(r.metrics.status)])
    np.testing.assert_allclose(np.asarray(both.ise)[0], good.ise, rtol=1e-10)
    assert np.all(np.isfinite(np.asarray(both.ise)))


@pytest.mark.slow
def test_noise_is_keyed():
    sc = _short(sensor=jaxvs.Sensor(pixel_noise=0.5))
    k = jax.random.key(3)
    a = jaxvs.simulate(sc, key=k, save_every=0).metrics.ise
    b = jaxvs.simulate(sc, key=k, save_every=0).metrics.ise
    c = jaxvs.simulate(sc, key=jax.random.key(4), save_every=0).metrics.ise
    clean = jaxvs.simulate(sc.replace(sensor=jaxvs.Sensor()), save_every=0).metrics.ise
    assert a == b and a != c and a != clean
    quiet = jaxvs.simulate(sc.replace(sensor=jaxvs.Sensor()), key=k, save_every=0).metrics.ise
    np.testing.assert_allclose(quiet, clean, rtol=1e-12)
