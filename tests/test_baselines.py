"""The comparison controllers (docs/model.md §12, jaxvs.model.baselines)."""

import jax
import numpy as np
import pytest

import jaxvs
from jaxvs.model import baselines, camera, controller, target
from jaxvs.sim import closed_loop


def _sc(**kw):
    return jaxvs.paper_scenario(**{"dtype": "float64", "duration": 1.0, **kw})


@pytest.mark.slow
def test_known_dynamics_keeps_the_true_parameters():
    sc = baselines.known_dynamics(_sc())
    r = jaxvs.simulate(sc, save_every=50)
    theta = np.asarray(jaxvs.theta_from_plant(sc.plant))
    np.testing.assert_array_equal(np.asarray(r.theta_hat),
                                  np.broadcast_to(theta, r.theta_hat.shape))
    assert float(r.metrics.param_error) < 1e-15 and int(r.metrics.status) == 0  # ulps


@pytest.mark.slow
def test_fixed_model_keeps_the_initial_estimate():
    sc = baselines.fixed_model(_sc())
    r = jaxvs.simulate(sc, save_every=50)
    np.testing.assert_array_equal(np.asarray(r.theta_hat),
                                  np.broadcast_to(sc.controller.theta_hat0, r.theta_hat.shape))


@pytest.mark.slow
def test_no_sigma_modification_is_L_zero():
    sc = _sc()
    a = jaxvs.simulate(baselines.no_sigma_modification(sc), save_every=0)
    b = jaxvs.simulate(sc.replace(controller=sc.controller.replace(L=np.zeros((7, 7)))),
                       save_every=0)
    np.testing.assert_array_equal(np.asarray(a.final.theta_hat), np.asarray(b.final.theta_hat))
    c = jaxvs.simulate(sc, save_every=0)
    assert np.abs(np.asarray(a.final.theta_hat) - np.asarray(c.final.theta_hat)).max() > 0


def test_ibvs_torque_at_a_state():
    """tau = K (qr' - q') + g(q; theta^(0)) with g written out from eq. (2) and qr' from the
    public reference rates; no adaptation (IBVS has no state: its rate is the empty ())."""
    sc = baselines.ibvs(_sc())
    assert isinstance(sc.controller, jaxvs.IBVS)
    rng = np.random.default_rng(2)
    q, dq = np.radians([35.0, 50.0]), rng.normal(0, 0.3, 2)
    th = np.asarray(sc.controller.theta_hat0)
    x = closed_loop.State(q=q, dq=dq, controller=(), z=np.array([0.6, -0.4]),
                          dz=np.array([0.1, 0.05]), xi_o=np.array([2.0, -1.0]),
                          dxi_o=np.array([5.0, 3.0])).unstacked()
    t = 0.3
    dx, out = closed_loop.rhs(closed_loop.derive(sc), x, t)
    xi = camera.project(sc.plant, sc.camera, q, target.position(sc.path, t))
    dqr, _ = controller.reference_rates(sc.controller, sc.plant, sc.camera_model, q, dq, xi,
                                        np.array([2.0, -1.0]), np.array([5.0, 3.0]),
                                        np.zeros(2), np.array([0.1, 0.05]), np.zeros(2))
    l1, g = 0.45, 9.81
    g2 = th[3] * g * np.sin(q[0] + q[1])
    g1 = (th[1] + l1 * th[4]) * g * np.sin(q[0]) + g2
    want = np.asarray(sc.controller.K) @ (np.asarray(dqr) - dq) + np.array([g1, g2])
    np.testing.assert_allclose(np.stack(out.tau), want, rtol=1e-12)
    assert dx.controller == () and dx.stacked().controller == ()


@pytest.mark.slow
def test_parameter_presets_batch_in_one_call():
    """The three parameter presets and the paper's law run as one vmapped batch (one
    program), equal to the runs one at a time; ibvs is its own program."""
    sc = _sc(duration=0.3)
    names = ("adaptive", "known_dynamics", "fixed_model", "no_sigma_mod")
    scs = [baselines.CONTROLLER_PRESETS[n](sc) for n in names]
    batch = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x, np.float64) for x in a]),
                                   *scs)
    m = jax.vmap(lambda s: jaxvs.simulate(s, save_every=0).metrics)(batch)
    for i, s in enumerate(scs):
        one = jaxvs.simulate(s, save_every=0).metrics
        np.testing.assert_allclose(m.ise[i], one.ise, rtol=1e-10)
    r = jaxvs.simulate(baselines.ibvs(sc), save_every=100)
    assert int(r.metrics.status) == 0
    # IBVS has no estimate of its own: the trajectory's theta_hat is its fixed theta_hat0.
    np.testing.assert_array_equal(np.asarray(r.theta_hat),
                                  np.broadcast_to(sc.controller.theta_hat0, r.theta_hat.shape))
    assert r.final.controller == ()


def test_unknown_controller_is_refused():
    """The law is an object now: a string (an old name such as "ibvs" included) is refused."""
    for name in ("pid", "ibvs"):
        with pytest.raises(jaxvs.ScenarioError, match="controller must be a control law"):
            jaxvs.simulate(_sc().replace(controller=name))
