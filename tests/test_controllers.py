"""The shipped laws' two forms agree: the scalar-form stages the loop runs
(``AdaptiveLaw.step_terms``, ``IBVS.step_terms``: the paper's equations component by
component, docs/model.md §6–§7, §10, §12) and the same laws written in arrays
(``AdaptiveLaw.torque``/``derivative``/``drift``, ``IBVS.torque``, built on
:func:`jaxvs.reference_rates` and the :class:`jaxvs.Observation`), which is what a user's law
is made of. Float64, at a state away from the start (joint rates, filter states and the
impedance output all non-zero), on the paper's arm with one point and with four, and on the
three-link arm. Tolerance 1e-9 relative: the same equations in another order (the array form
inverts J, or J^T J, by its adjugate as the scalar form does, but the regressor and the
reference rates are assembled in another order)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvs
from jaxvs.control.interface import Controller
from jaxvs.sim.closed_loop import derive, filter_accels, initial_state, reading, sense_obstacle

jax.config.update("jax_enable_x64", True)
RTOL = 1e-9


def _cases():
    paper = jaxvs.paper_scenario(duration=0.1, dtype="float64")
    return {"paper": paper, "pattern": paper.replace(pattern=jaxvs.square_pattern(paper)),
            "three_link": jaxvs.three_link_scenario(duration=0.1, dtype="float64")}


def _reading(sc):
    """A Reading of ``sc`` at a state away from the start, and the loop-form law."""
    sc = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), sc)
    P = derive(sc)
    x = initial_state(P, sc)
    n = len(x.q)
    rng = np.random.default_rng(n + (P.n_points or 0))
    shift = lambda c, s: tuple(a + s * rng.normal() for a in c)  # noqa: E731
    x = x.replace(q=shift(x.q, 0.05), dq=shift(x.dq, 0.3), z=shift(x.z, 0.01),
                  dz=shift(x.dz, 0.05), xi_o=shift(x.xi_o, 3.0), dxi_o=shift(x.dxi_o, 20.0))
    arm = P.arm
    tr = arm.trig(x.q)
    p = arm.tip(tr)
    s_o = P.path.position_terms(jnp.asarray(0.3))
    if P.n_points:
        xi = tuple(arm.project(P.kc, tr, p, (s_o[0] + d[0], s_o[1] + d[1])) for d in P.points)
    else:
        xi = arm.project(P.kc, tr, p, s_o)
    _, f_img = sense_obstacle(P, tr, p)
    ddz, ddxo = filter_accels(P, x, s_o, f_img)
    return P, x, reading(P, jnp.asarray(0.3), x.q, x.dq, tr, xi, x, ddxo, ddz, f_img)


def _close(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * np.abs(b).max())


@pytest.mark.slow
@pytest.mark.parametrize("case", ["paper", "pattern", "three_link"])
@pytest.mark.parametrize("held", [False, True])
def test_the_paper_laws_scalar_form_is_its_array_form(case, held):
    sc = _cases()[case]
    for law in (sc.controller, jaxvs.baselines.ibvs(sc).controller):
        P, x, rd = _reading(sc.replace(controller=law))
        arrays = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), law)
        view = P.law.state_view(x.controller)
        fast = P.law.step_terms(rd, x.controller, held)
        slow = Controller.step_terms(arrays, rd, view, held)  # the generic path, in arrays
        _close(jnp.stack(fast[0]), jnp.stack(slow[0]))  # the torque
        if isinstance(law, jaxvs.AdaptiveLaw):
            _close(jnp.stack(fast[1].theta_hat), slow[1].theta_hat)  # the state's rate
            # the held form's rate inside a tick: drive + drift (rk4_held, docs/model.md §11)
            if held:
                a = P.law.held_rate_terms(fast[1], x.controller, P.arm).theta_hat
                b = Controller.held_rate_terms(arrays, slow[1], view, P.arm).theta_hat
                _close(jnp.stack(a), b)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["paper", "pattern", "three_link"])
def test_reference_rates_are_the_arm_models_reference(case):
    from jaxvs.control.interface import observe

    P, x, rd = _reading(_cases()[case])
    law = P.law
    dqr, ddqr, _ = P.arm.reference(law.Lambda, rd.kc, rd.tr, rd.q, rd.dq, rd.xi, rd.e,
                                   rd.dxi_o, rd.ddxi_o, rd.v_hat, rd.dv_hat, rd.n_points > 0)
    a, b = jaxvs.reference_rates(observe(rd), _cases()[case].controller.Lambda)
    _close(a, jnp.stack(dqr))
    _close(b, jnp.stack(ddqr))
