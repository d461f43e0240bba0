"""A user's law with a state of its own, written here in ``jnp`` arrays (not in the library):
the paper's law with Narendra's e-modification added to its adaptation (the second example of
docs/guides/custom_controller.md), ``theta^' = Gamma Y^T nu' - L theta^ - sigma |nu'|
theta^``, whose state is the estimate itself, one (7,) array. With ``sigma = 0`` it is the
paper's law: its runs equal those of :class:`jaxvs.AdaptiveLaw` (the scalar-form stages) to
float64 rounding, in the continuous loop and under each update form of a digital controller
(``rk4_held`` keeps only its :meth:`drift` evolving inside a tick); as a discrete-time law
whose tick update is one Euler step, it equals the ``euler`` form. (A state leaf with a shape
made the loop's finiteness test, elementwise over the leaves, a (7,) status: the scan
refused its own carry.)

Tolerance (float64, 0.2 s, RTOL = 1e-12 of each trajectory's largest value): the two forms
compute the same equations in a different order (a linear solve against the closed-form
inverse, matrix products against sums of components); measured 1.2e-15 at most, so a margin
of about 1000.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs

RTOL = 1e-12
DURATION = 0.2  # s


class EModLaw(jaxvs.Controller):
    """The paper's law (eq. 15) with the e-modification added to its adaptation (eq. 18)."""

    Lambda: jax.Array = jaxvs.array_field(15.0 * np.eye(2))
    K: jax.Array = jaxvs.array_field(100.0 * np.eye(2))
    Gamma: jax.Array = jaxvs.array_field(0.9 * np.eye(7))
    L: jax.Array = jaxvs.array_field(0.00025 * np.eye(7))
    sigma: jax.Array = jaxvs.array_field(0.0)
    theta_hat0: jax.Array = jaxvs.array_field(0.6 * np.asarray(jaxvs.Plant().theta()))

    def init(self, obs):
        return self.theta_hat0

    def _nu_Y(self, obs):
        dqr, ddqr = jaxvs.reference_rates(obs, self.Lambda)
        return dqr - obs.dq, obs.regressor(ddqr, dqr)

    def torque(self, obs, theta_hat):
        nu, Y = self._nu_Y(obs)
        return self.K @ nu + Y @ theta_hat

    def derivative(self, obs, theta_hat):
        nu, Y = self._nu_Y(obs)
        return (self.Gamma @ (Y.T @ nu) - self.L @ theta_hat
                - self.sigma * jnp.linalg.norm(nu) * theta_hat)

    def drift(self, theta_hat):
        return -self.L @ theta_hat

    def estimate(self, theta_hat):
        return theta_hat


class EModTick(EModLaw):
    """The same law as a discrete-time law: one Euler step of its estimate per tick."""

    discrete = True

    def update(self, obs, theta_hat, dt):
        return theta_hat + dt * self.derivative(obs, theta_hat)


def assert_same_runs(a, b):
    for k in ("q", "dq", "theta_hat", "tau", "xi_err"):
        x, y = np.asarray(getattr(a, k)), np.asarray(getattr(b, k))
        assert x.shape == y.shape and np.all(np.isfinite(x)), k
        np.testing.assert_allclose(y, x, rtol=0, atol=RTOL * np.max(np.abs(x)), err_msg=k)
    for k in ("ise", "max_err", "effort", "param_error"):
        np.testing.assert_allclose(float(getattr(b.metrics, k)), float(getattr(a.metrics, k)),
                                   rtol=RTOL, err_msg=k)


@pytest.mark.slow
@pytest.mark.parametrize("digital", [None, "rk4", "rk4_held", "euler"])
def test_a_law_with_a_vector_state_is_the_paper_law_with_its_term_off(digital):
    kw = {} if digital is None else {"control_period": 1e-3, "control_update": digital}
    sc = jaxvs.paper_scenario(dtype="float64", duration=DURATION, **kw)
    paper = jaxvs.simulate(sc, save_every=10)
    mine = jaxvs.simulate(sc.replace(controller=EModLaw()), save_every=10)
    assert int(mine.metrics.status) == 0
    assert mine.controller.shape == (paper.t.shape[0], 7)  # the law's state trajectory
    np.testing.assert_array_equal(mine.theta_hat, mine.controller)  # estimate() = the state
    assert_same_runs(paper, mine)
    # the e-modification on: another run, its estimate pulled towards 0
    emod = jaxvs.simulate(sc.replace(controller=EModLaw(sigma=np.array(5.0))), save_every=10)
    assert int(emod.metrics.status) == 0
    assert np.linalg.norm(emod.theta_hat[-1]) < np.linalg.norm(paper.theta_hat[-1])


@pytest.mark.slow
def test_a_discrete_time_law_with_a_vector_state():
    sc = jaxvs.paper_scenario(dtype="float64", duration=DURATION, control_period=1e-3,
                              control_update="euler")
    assert_same_runs(jaxvs.simulate(sc.replace(controller=EModLaw()), save_every=10),
                     jaxvs.simulate(sc.replace(controller=EModTick()), save_every=10))
