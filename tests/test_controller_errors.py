"""A user's law that does not fit the controller interface is refused before anything compiles,
with a :class:`jaxvs.ControllerError` naming the law, the method and what is wrong
(docs/bad_inputs.md, "Your own law"; docs/guides/custom_controller.md): a torque of the wrong
shape or dtype or not an array, a state rate (``derivative``, ``drift``, ``update``) that does
not match the law's state, an initial state of another dtype, a read of something the
observation does not have, a missing method; a gain that is not a number or an array is
refused by the scenario's validation. The laws are written here, not in the library; the
checks trace the law once on one run's shapes (``jax.eval_shape``), so no run compiles.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.sim import rollout

DIGITAL = {"control_period": 1e-3}


class PD(jaxvs.Controller):
    """``tau = J^T Kp e - Kd q'``: a law that fits; its subclasses below break one rule."""

    Kp: jax.Array = jaxvs.array_field([0.03, 0.03])
    Kd: jax.Array = jaxvs.array_field([60.0, 60.0])

    def torque(self, obs, state):
        return obs.J.T @ (jnp.tile(self.Kp, obs.m) * obs.e) - self.Kd * obs.dq


class Leaky(PD):
    """A law with a state ``s`` (2,), ``s' = -s``."""

    def init(self, obs):
        return jnp.zeros(2, obs.q.dtype)

    def derivative(self, obs, s):
        return -s

    def drift(self, s):
        return -s


class ThreeTorques(PD):
    def torque(self, obs, state):
        return jnp.zeros(3, obs.q.dtype)


class Float32Torque(PD):
    def torque(self, obs, state):
        return jnp.zeros(2, jnp.float32)


class IntTorque(PD):
    def torque(self, obs, state):
        return jnp.zeros(2, jnp.int32)


class NoReturn(PD):
    def torque(self, obs, state):
        obs.J.T @ obs.e


class TextTorque(PD):
    def torque(self, obs, state):
        return "tau"


class LongDerivative(Leaky):
    def derivative(self, obs, s):
        return jnp.zeros(3, obs.q.dtype)


class TupleDerivative(Leaky):
    def derivative(self, obs, s):
        return (-s,)


class Float32Derivative(Leaky):
    def derivative(self, obs, s):
        return (-s).astype(jnp.float32)


class ShortDrift(Leaky):
    def drift(self, s):
        return -s[:1]


class IntState(Leaky):
    def init(self, obs):
        return jnp.zeros(2, jnp.int32)


class ReadsMissing(PD):
    def torque(self, obs, state):
        return obs.J.T @ obs.err


class Named(PD):
    name: str = "pd"


class NoTorque(jaxvs.Controller):
    Kp: float = 1.0


class Tick(Leaky):
    discrete = True


class TickTuple(Leaky):
    discrete = True

    def update(self, obs, s, dt):
        return (s,)


def refused(law, match, error=jaxvs.ControllerError, **changes):
    traces = rollout.TRACE_COUNT[0]
    with pytest.raises(error, match=match):
        jaxvs.paper_scenario(dtype="float64", duration=0.01, controller=law, **changes)
    assert rollout.TRACE_COUNT[0] == traces  # refused before anything compiled


def test_laws_that_fit_are_accepted():
    for law, changes in ((PD(), {}), (Leaky(), {}), (Leaky(), {"control_update": "rk4_held",
                                                                **DIGITAL})):
        sc = jaxvs.paper_scenario(dtype="float64", duration=0.01, controller=law, **changes)
        assert sc.controller is law


@pytest.mark.parametrize("law,match", [
    (ThreeTorques(), r"^ThreeTorques\.torque must return shape \(2,\) \(one torque per joint, "
                     r"N m\), got shape \(3,\)(?:\n|$)"),
    (Float32Torque(), r"^Float32Torque\.torque must return the run's dtype float64, got float32 "
                      r"\(build constants from the observation or the law's gains, e\.g\. "
                      r"jnp\.asarray\(x, obs\.q\.dtype\)\)(?:\n|$)"),
    (IntTorque(), r"^IntTorque\.torque must return the run's dtype float64, got int32"),
    (PD(Kd=np.full((2, 2), 60.0)), r"^PD\.torque must return shape \(2,\) \(one torque per "
                                   r"joint, N m\), got shape \(2, 2\)(?:\n|$)"),
    (PD(Kp=np.full(3, 0.03)), r"^PD\.torque failed while the loop was traced: TypeError: mul "
                              r"got incompatible shapes for broadcasting: \(3,\), \(2,\)\."),
    (NoReturn(), r"^NoReturn\.torque must return an array of shape \(2,\), got NoneType(?:\n|$)"),
    (TextTorque(), r"^TextTorque\.torque must return an array of shape \(2,\), got str(?:\n|$)"),
])
def test_a_torque_of_the_wrong_shape_dtype_or_type(law, match):
    refused(law, match)


@pytest.mark.parametrize("law,match,changes", [
    (LongDerivative(), r"^LongDerivative\.derivative must match the law's state leaf by leaf: "
                       r"a leaf of shape \(2,\) and dtype float64 got shape \(3,\) and dtype "
                       r"float64(?:\n|$)", {}),
    (TupleDerivative(), r"^TupleDerivative\.derivative must return the structure of the law's "
                        r"state PyTreeDef\(\*\), got PyTreeDef\(\(\*,\)\)(?:\n|$)", {}),
    (Float32Derivative(), r"^Float32Derivative\.derivative must match the law's state leaf by "
                          r"leaf: a leaf of shape \(2,\) and dtype float64 got shape \(2,\) and "
                          r"dtype float32(?:\n|$)", {}),
    (ShortDrift(), r"^ShortDrift\.drift must match the law's state leaf by leaf: a leaf of "
                   r"shape \(2,\) and dtype float64 got shape \(1,\)",
     {"control_update": "rk4_held", **DIGITAL}),
    (IntState(), r"^IntState\.init must return a pytree of float64 arrays \(the run's dtype\), "
                 r"got a leaf of int32(?:\n|$)", {}),
    (TickTuple(), r"^TickTuple\.update must return the structure of the law's state "
                  r"PyTreeDef\(\*\), got PyTreeDef\(\(\*,\)\)(?:\n|$)", DIGITAL),
])
def test_a_state_rate_that_does_not_match_the_state(law, match, changes):
    refused(law, match, **changes)


def test_the_drift_is_checked_where_it_is_read():
    """``drift`` is read by the ``rk4_held`` form alone: elsewhere a wrong one is not traced."""
    jaxvs.paper_scenario(dtype="float64", duration=0.01, controller=ShortDrift())


def test_a_read_of_something_the_observation_does_not_have():
    refused(ReadsMissing(), r"^the law reads obs\.err, which the observation does not have; an "
                            r"Observation has: t, q, dq, xi, xi_d, xi_o, dxi_o, ddxi_o, e, "
                            r"v_hat, dv_hat, J, J_o, dJ, dJ_o, f_img, kc, model, tr, n, m, xi_r, "
                            r"dxi_r, ddxi_r, de_hat, gravity\(theta\), inertia\(theta\), "
                            r"coriolis\(theta\), regressor\(qa, qb\) "
                            r"\(docs/guides/custom_controller\.md\)(?:\n|$)")


def test_a_gain_that_is_not_a_number_or_an_array():
    refused(Named(), r"^controller\.name must be a real number or array, got 'pd'(?:\n|$)",
            jaxvs.ScenarioError)
    refused(PD(Kp="high"), r"^controller\.Kp must be a real number or array, got 'high'(?:\n|$)",
            jaxvs.ScenarioError)


def test_a_missing_method_and_a_discrete_law_without_a_digital_controller():
    refused(NoTorque(), r"^NoTorque must define torque\(self, obs, state\) -> \(n,\) joint "
                        r"torques(?:\n|$)")
    refused(Tick(), r"^Tick is a discrete-time law \(discrete = True\): it needs a digital "
                    r"controller, control_period > 0 \(s\)(?:\n|$)")
    refused(Tick(), r"^Tick sets discrete = True and must define update\(self, obs, state, "
                    r"dt\)(?:\n|$)", **DIGITAL)


def test_simulate_refuses_a_law_put_in_by_replace():
    """``Scenario.replace`` does not validate; :func:`jaxvs.simulate` does, before compiling."""
    sc = jaxvs.paper_scenario(dtype="float64", duration=0.01)
    traces = rollout.TRACE_COUNT[0]
    with pytest.raises(jaxvs.ControllerError, match=r"^ThreeTorques\.torque must return shape"):
        jaxvs.simulate(sc.replace(controller=ThreeTorques()))
    assert rollout.TRACE_COUNT[0] == traces
    assert np.shape(PD().Kp) == (2,)
