"""jaxvs against independent implementations of the same equations (docs/model.md §2–§8):
``benchmarks/reference_numpy.py`` (plain NumPy, written from the specification alone, closed-form
Jacobians derived separately) and SciPy's adaptive ``solve_ivp`` on that right-hand side."""

import sys
from pathlib import Path

import numpy as np
import pytest

import jaxvs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
ref = pytest.importorskip("reference_numpy")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["refractory", "attractive", "off"])
def test_matches_numpy_reference_step_for_step(mode):
    """Same RK4, same dt, float64: only rounding differs, amplified by the closed loop over
    5000 steps (observed ~1e-12); 1e-9 leaves margin and still catches any sign or term."""
    p = ref.paper_params(force_mode=mode)
    x_ref = ref.simulate_rk4(p, ref.initial_state(p), 1e-3, 5000)[0]
    sc = jaxvs.paper_scenario(dtype="float64", duration=5.0, force_mode=mode)
    x = np.asarray(jaxvs.simulate(sc, save_every=0).final.flat())
    np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-9 * np.abs(x_ref).max())


@pytest.mark.slow
def test_outputs_match_numpy_reference():
    p = ref.paper_params()
    sc = jaxvs.paper_scenario(dtype="float64", duration=3.0)
    r = jaxvs.simulate(sc, save_every=500)
    xs = ref.trajectory_rk4(p, ref.initial_state(p), 1e-3, 3000)[::500, 0]
    out = ref.outputs(xs, np.asarray(r.t), p)
    np.testing.assert_allclose(r.xi_err, out["e"], rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(r.tau, out["tau"], rtol=1e-8, atol=1e-7)
    np.testing.assert_allclose(r.clearance, out["clearance"], rtol=1e-9)


@pytest.mark.slow
def test_rk4_at_1ms_matches_adaptive_integration():
    """docs/model.md §8: RK4 at 1 ms agrees with an adaptive solver to ~1e-8 rad in q. Over 2 s
    (before the obstacle), against RK45 at rtol = atol = 1e-10: observed 3.5e-10 rad."""
    p = ref.paper_params()
    x_ivp = ref.simulate_scipy(p, ref.initial_state(p)[0], 2.0, rtol=1e-10, atol=1e-10)
    sc = jaxvs.paper_scenario(dtype="float64", duration=2.0)
    q = np.asarray(jaxvs.simulate(sc, save_every=0).final.q)
    np.testing.assert_allclose(q, x_ivp[:2], atol=1e-8)


@pytest.mark.slow
def test_paper_run_matches_numpy_reference_over_20s():
    """The whole paper run (docs/model.md §8, revision 2: centre (0.5, -0.45), filter started
    from the first image), float64 RK4 1 ms, 20 s: final q within 1e-9 rad of the NumPy
    reference (observed ~1e-15: the loop is asymptotically stable, rounding does not grow)."""
    p = ref.paper_params()
    x_ref = ref.simulate_rk4(p, ref.initial_state(p), 1e-3, 20000)[0]
    r = jaxvs.simulate(jaxvs.paper_scenario(dtype="float64"), save_every=0)
    np.testing.assert_allclose(np.asarray(r.final.q), x_ref[:2], rtol=0, atol=1e-9)
    assert int(r.metrics.status) == 0
