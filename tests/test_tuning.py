"""Gradient tests of the tuning objective (jaxvs.tuning), in float64.

All gradient tests share one batch shape (2 runs), one horizon (0.6 s) and the explicit Euler
step, so each compiled program (reverse checkpointed, reverse plain, forward, forward-only
value) is built once: compilation dominates the cost of this file. The tests check autodiff
of the *discrete* closed loop, so the integrator does not matter for what is tested; Euler
makes the step four times smaller to compile than RK4.

Obstacle active: centre (0.87, -0.43) m, so the end effector enters the r-zone at ~0.08 s and
leaves it at ~0.33 s (the run crosses the refractory switch twice). Inactive: the same
program with the obstacle out of reach, and ``force_mode="off"``.
"""

import functools
import re

import jax
import numpy as np
import pytest

from jaxvs._speed.remat import segment
from jaxvs.sim import rollout
from jaxvs.sim.batch import batch_scenarios
from jaxvs.sim.scenario import paper_scenario
from jaxvs.tuning import (BatchObjective, GainSpec, Objective, TuningError, evaluate,
                          grid_counts, grid_search, parametrize, tune)

HORIZON = 0.6  # s
NEAR, FAR = (0.76, -0.38), (3.0, 3.0)  # obstacle centres, m (NEAR: entered by 0.6 s)
SPECS = (GainSpec("Lambda"), GainSpec("K"), GainSpec("Gamma", shared=True),
         GainSpec("L", shared=True), GainSpec("Mm", lower=1e-3),
         GainSpec("Bb", transform="softplus"), GainSpec("Kk", lower=5.0, upper=100.0))
OBJ = Objective(horizon=HORIZON, checkpoint_every=100)

# Central differences in the unconstrained parameters with step H_FD. Smooth runs: the
# truncation error is O(H² J''') ~ 1e-10 relative and round-off ~ 1e-16 / H ~ 1e-11, so 1e-6
# is a safe tolerance. The refractory force k (|d| - r) is continuous with a slope jump at
# |d| = r, so the discrete map is piecewise smooth in the parameters, with a kink only where
# some step switches sides; a ±H_FD change moves the crossing by ~H_FD × 0.05 s = 5e-7 s, far
# less than the 1 ms step, so almost surely no step switches inside the FD interval; even if
# one did, the error would be about one step's share of the force-induced gradient
# (~1/250 of it). RTOL_ACTIVE = 1e-4 leaves a margin above the measured ~1e-8.
H_FD = 1e-5
RTOL_SMOOTH, RTOL_ACTIVE = 1e-6, 1e-4
ATOL = 1e-9  # relative to the largest gradient component (for the tiny d/dL)


def _batch(center, force_mode="refractory"):
    sc = paper_scenario(dtype="float64", integrator="euler", duration=HORIZON,
                        force_mode=force_mode)
    sc = sc.replace(obstacle=sc.obstacle.replace(center=np.array(center)))
    other = sc.replace(plant=sc.plant.replace(m2=4.44 * 1.15, I1=1.27 * 0.9))
    return [sc, other]


@functools.lru_cache(maxsize=None)
def _parametrization():
    return parametrize(SPECS, dtype=np.float64)


@functools.lru_cache(maxsize=None)
def _grad(center, force_mode="refractory", mode="reverse", checkpoint_every=None):
    obj = Objective(horizon=HORIZON, checkpoint_every=checkpoint_every)
    f = BatchObjective(_parametrization(), _batch(center, force_mode), obj, mode=mode)
    val, g, info = f.value_and_grad(_parametrization().init)
    return f, float(val), jax.tree_util.tree_map(np.asarray, g), info


def _flat(g):
    return np.concatenate([np.ravel(g[s.name]) for s in SPECS])


def _fd(f):
    p0 = _parametrization().init
    out = []
    for s in SPECS:
        for k in range(np.size(p0[s.name])):
            vals = []
            for sign in (1, -1):
                p = dict(p0)
                p[s.name] = p0[s.name].at[k].add(sign * H_FD)
                vals.append(float(f.value(p)[0]))
            out.append((vals[0] - vals[1]) / (2 * H_FD))
    return np.array(out)


def _assert_close(g, ref, rtol):
    err = np.abs(g - ref)
    tol = rtol * np.abs(ref) + ATOL * np.abs(ref).max()
    assert np.all(err <= tol), f"max rel err {np.max(err / np.maximum(np.abs(ref), 1e-300))}"


@pytest.mark.slow
def test_gradient_matches_fd_obstacle_active():
    f, _, g, info = _grad(NEAR)
    zone = np.asarray(info["metrics"].zone_penalty)
    assert np.all(zone > 1e-7), "the runs must enter the r-zone for this test to mean anything"
    assert int(info["n_masked"]) == 0
    _assert_close(_flat(g), _fd(f), RTOL_ACTIVE)


@pytest.mark.slow
def test_gradient_matches_fd_obstacle_inactive():
    f, _, g, info = _grad(FAR)
    assert np.all(np.asarray(info["metrics"].zone_penalty) == 0)
    _assert_close(_flat(g), _fd(f), RTOL_SMOOTH)


@pytest.mark.slow
def test_gradient_matches_fd_force_off():
    # force_mode='off' through forward mode (cheaper to compile than another reverse program);
    # with the obstacle near, the zone metric still accumulates while no force acts.
    f, _, g, info = _grad(NEAR, "off", mode="forward")
    assert np.all(np.asarray(info["metrics"].zone_penalty) > 1e-7)
    _assert_close(_flat(g), _fd(f), RTOL_SMOOTH)
    # An obstacle out of reach under 'refractory' is the 'off' program exactly (the switch
    # selects 0): same gradient, here also across forward and (checkpointed) reverse mode.
    _, _, g_off_far, _ = _grad(FAR, "off", mode="forward")
    _, _, g_far, _ = _grad(FAR)
    np.testing.assert_allclose(_flat(g_far), _flat(g_off_far), rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_reverse_matches_forward_mode():
    _, v_rev, g_rev, _ = _grad(NEAR)
    _, v_fwd, g_fwd, _ = _grad(NEAR, mode="forward")
    assert v_rev == pytest.approx(v_fwd, rel=1e-12)
    np.testing.assert_allclose(_flat(g_fwd), _flat(g_rev), rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_checkpointed_equals_plain_gradient():
    # the default checkpointing (``checkpoint_every=None``) stores every step's state here:
    # one segment of the 600 steps (``jaxvs._speed.remat.segment``)
    batch = batch_scenarios(_batch(NEAR), HORIZON)
    assert segment(*rollout.loop_carry(batch)) == 600
    _, v_ck, g_ck, _ = _grad(NEAR)
    _, v_pl, g_pl, _ = _grad(NEAR, checkpoint_every=0)
    assert v_ck == pytest.approx(v_pl, rel=1e-13)
    np.testing.assert_allclose(_flat(g_ck), _flat(g_pl), rtol=1e-10, atol=1e-14)


@pytest.mark.slow
def test_diverging_run_is_masked():
    good, _ = _batch(NEAR)
    # A joint-speed limit of 1 rad/s: the start-up motion flags the run OVERSPEED at once.
    bad = good.replace(max_joint_speed=1.0)
    f_bad = BatchObjective(_parametrization(), [good, bad], OBJ)
    # [good, good] has the same mean as the batch [good] alone.
    f_ref = BatchObjective(_parametrization(), [good, good], OBJ)
    v_bad, g_bad, info = f_bad.value_and_grad(_parametrization().init)
    v_ref, g_ref, _ = f_ref.value_and_grad(_parametrization().init)
    assert int(info["n_masked"]) == 1 and not bool(info["valid"][1])
    assert int(info["metrics"].status[1]) != 0
    g_bad, g_ref = _flat(g_bad), _flat(g_ref)
    assert np.all(np.isfinite(g_bad))
    np.testing.assert_allclose(g_bad, g_ref, rtol=1e-12, atol=0)
    # The masked run is charged P / n in the value but gives no gradient.
    assert float(v_bad) == pytest.approx(float(v_ref) + OBJ.diverged_loss / 2, rel=1e-12)


def test_parametrization_round_trip_and_bounds():
    pm = _parametrization()
    vals = pm.values(pm.init)
    np.testing.assert_allclose(vals["Lambda"], [15, 15], rtol=1e-14)
    np.testing.assert_allclose(vals["Kk"], [30, 30], rtol=1e-14)
    np.testing.assert_allclose(vals["Bb"], [1, 1], rtol=1e-14)
    np.testing.assert_allclose(vals["L"], np.full(7, 2.5e-4), rtol=1e-12)
    big = {k: v + 5.0 for k, v in pm.init.items()}
    small = {k: v - 5.0 for k, v in pm.init.items()}
    assert np.all(np.asarray(pm.values(big)["Kk"]) < 100.0)
    assert np.all(np.asarray(pm.values(small)["Kk"]) > 5.0)
    assert np.all(np.asarray(pm.values(small)["Mm"]) > 1e-3)
    assert np.all(np.asarray(pm.values(small)["Bb"]) > 0)
    back = pm.params_from_values({k: np.asarray(v) for k, v in vals.items()})
    for k in back:
        np.testing.assert_allclose(back[k], pm.init[k], rtol=1e-9, atol=1e-9)
    assert grid_counts(3, 40) == [4, 3, 3] and grid_counts(1, 7) == [7]


def test_bad_inputs_raise_before_compiling():
    n0 = rollout.TRACE_COUNT[0]
    sc = paper_scenario(dtype="float64", duration=HORIZON)
    with pytest.raises(TuningError, match="Foo"):
        tune(sc, "Lambda,Foo", iters=2, progress=False)
    with pytest.raises(TuningError, match=r"Kk\.lower"):
        parametrize([GainSpec("Kk", lower=-1.0)])
    with pytest.raises(TuningError, match=r"Kk\.upper"):
        parametrize([GainSpec("Kk", upper=0.0)])
    with pytest.raises(TuningError, match="iters"):
        tune(sc, "Lambda", iters=0, progress=False)
    with pytest.raises(TuningError, match="Kk"):  # start value outside its bounds
        parametrize([GainSpec("Kk", lower=40.0)])
    with pytest.raises(TuningError, match="duration"):  # 0.6005 s is not a whole number of steps
        BatchObjective(_parametrization(), sc, Objective(horizon=0.6005))
    with pytest.raises(TuningError, match="w_zone"):
        tune(sc, "Lambda", Objective(w_zone=-1.0), iters=1, progress=False)
    for bad in (-1, 1.5, "auto"):
        with pytest.raises(TuningError, match=r"^Objective\.checkpoint_every must be an integer "
                                              r">= 0 or None, got "):
            tune(sc, "Lambda", Objective(checkpoint_every=bad), iters=1, progress=False)
    with pytest.raises(TuningError, match=r"^Objective\.save_every must be an integer >= 0, "):
        tune(sc, "Lambda", Objective(save_every=None), iters=1, progress=False)
    with pytest.raises(TuningError, match="mode"):
        tune(sc, "Lambda", iters=1, mode="sideways", progress=False)
    assert rollout.TRACE_COUNT[0] == n0


def test_tuning_inputs_name_what_is_wrong_and_accept_numpy_scalars():
    """tune([]) and tune("paper") name the argument (they were an IndexError and an
    AttributeError); evaluate refuses invalid gains (K = -I, NaN) instead of reporting the
    runs as diverged; NumPy scalars are numbers and integers like Python's."""
    import jaxvs
    from jaxvs.tuning import make_optimizer

    n0 = rollout.TRACE_COUNT[0]
    sc = paper_scenario(duration=HORIZON)
    for bad, got in (([], "list []"), ("paper", "str 'paper'")):
        with pytest.raises(TuningError, match=r"^scenarios must be a Scenario \(one run or a "
                                              r"batch\) or a non-empty sequence of Scenarios, "
                                              rf".*, got {re.escape(got)}$"):
            tune(bad, "Lambda", iters=1, progress=False)
    for name in ("K", "gains.K", "controller.K"):  # a gain set {name: value}, any of its names
        with pytest.raises(TuningError, match=r"^evaluate: invalid gains: controller\.K must be "
                                              r"positive definite .*got min eigenvalue -1$"):
            evaluate({name: -np.eye(2)}, sc, OBJ)
    with pytest.raises(TuningError, match=r"^evaluate: invalid gains: controller\.K must be "
                                          r"finite"):
        evaluate({"K": np.full((2, 2), np.nan)}, sc, OBJ)
    with pytest.raises(TuningError, match=r"^evaluate: invalid gains: gains\.b0 must be > 0"):
        evaluate(jaxvs.Gains(b0=-1.0), sc, OBJ)  # a Gains: the filters' gain set
    with pytest.raises(TuningError, match=r"^evaluate: invalid gains: unknown field name 'Kp'"):
        evaluate({"Kp": 1.0}, sc, OBJ)
    Objective(w_ise=np.float32(1e-3), horizon=np.float64(0.6), checkpoint_every=np.int64(100),
              save_every=np.int32(0), noise_seed=np.int64(3),
              extra=((np.float32(1.0), len),)).check()
    make_optimizer(np.float32(0.1), np.int64(5), clip=np.float32(1.0))
    parametrize([GainSpec("Kk", lower=np.float32(5.0), upper=np.float64(100.0))])
    with pytest.raises(TuningError, match="iters must be an integer >= 1, got True"):
        make_optimizer(0.1, True)
    assert rollout.TRACE_COUNT[0] == n0


@pytest.mark.slow
def test_tune_reduces_objective_and_reuses_compiled_gradient():
    # Same settings and batch shape as the gradient tests: tune() reuses their compiled program.
    res = tune(_batch(NEAR), parametrization=_parametrization(), objective=OBJ, iters=3, lr=0.05,
               progress=False)
    loss = res.history["loss"]
    assert len(loss) == 3 and np.all(np.isfinite(loss)) and loss[-1] < loss[0]
    assert res.n_simulations == 6 and set(res.gains) == {s.name for s in SPECS}


@pytest.mark.slow
def test_grid_search_runs_the_tuning_objective_through_the_study_engine():
    # budget 1: the only grid point is the starting gains, so its objective is the batch
    # objective there (computed from the runs' metrics instead of inside the jitted loss).
    f = BatchObjective(_parametrization(), _batch(NEAR), OBJ)
    grid = grid_search(_parametrization(), _batch(NEAR), OBJ, budget=1, progress=False)
    assert grid["n_points"] == 1 and grid["n_simulations"] == 2
    assert grid["objective"] == pytest.approx(float(f.value(_parametrization().init)[0]),
                                              rel=1e-9)
    assert grid["timings"]["runs_computed"] == 2
    extra = Objective(horizon=HORIZON, extra=((1.0, _final_q1),))
    with pytest.raises(TuningError, match="extra"):
        grid_search(_parametrization(), _batch(NEAR), extra, budget=1)


def _final_q1(rollout):
    return rollout.final.q[0]


@pytest.mark.slow
def test_pmap_keyword_still_accepted_with_a_warning():
    f = BatchObjective(_parametrization(), _batch(NEAR), OBJ)
    with pytest.warns(DeprecationWarning, match="parametrization"):
        out = evaluate(_parametrization().init, _batch(NEAR), OBJ, pmap=_parametrization())
    assert out["objective"] == pytest.approx(float(f.value(_parametrization().init)[0]),
                                             rel=1e-12)
