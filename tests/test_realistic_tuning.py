"""Tuning the velocity filter (b0, b1) with the other gains under realistic_scenario(), over
several update forms of the digital controller at once (groups of batches), the staged tuner
(jaxvs.tuning.staged) and sweeps/tune_realistic.py.

The gradient test and the script test use the same tuning settings (12 scalars, 2 plants,
0.1 s, forward mode), so the compiled value and gradient programs are shared."""

import json

import numpy as np
import pytest
from helpers import run_script

import jaxvs
from jaxvs.sim import rollout
from jaxvs.studies.axes import set_diagonal
from jaxvs.sim.scenario import validate
from jaxvs.tuning import (TUNABLE, BatchObjective, Objective, TuningError, evaluate,
                          parametrize, plant_batch, tune)
from jaxvs.tuning import staged
from jaxvs.tuning.parametrization import filter_bounds
SPEC = "b0,b1,Lambda,K,Mm,Bb,Kk"  # the script's default
HORIZON = 0.1


def test_filter_scalars_are_tunable_with_stable_bounds():
    traces = rollout.TRACE_COUNT[0]
    assert TUNABLE["b0"] == ("scalar", 1) and TUNABLE["b1"] == ("scalar", 1)
    sc = jaxvs.realistic_scenario(dtype="float64")
    pz = parametrize("b0,b1,Kk", sc, dtype=np.float64)
    assert pz.size == 4
    hi = filter_bounds(1e-3)
    assert {s.name: s.upper for s in pz.specs if s.name in ("b0", "b1")} == {
        "b0": hi["b0"][1], "b1": hi["b1"][1]}
    # Round trip: values -> parameters -> values and gains (scalars stay scalars).
    p = pz.params_from_values({"b0": 2500.0, "b1": 100.0, "Kk": [20.0, 40.0]})
    v = pz.values(p)
    np.testing.assert_allclose(v["b0"], [2500.0], rtol=1e-12)
    np.testing.assert_allclose(v["b1"], [100.0], rtol=1e-12)
    g = pz.apply(p, sc).gains
    assert np.shape(g.b0) == () and float(g.b1) == pytest.approx(100.0, rel=1e-12)
    alone = pz.apply(p, sc.gains)  # the filters' gains alone, as before
    assert np.shape(alone.b0) == () and float(alone.b0) == float(g.b0)
    np.testing.assert_array_equal(alone.Kk, g.Kk)
    np.testing.assert_allclose(pz.gains_dict(pz.init)["b0"], [4e4], rtol=1e-12)
    # Any parameter maps inside the bounds, and the bounds keep the RK4 filter stable.
    huge = {k: u + 50.0 for k, u in pz.init.items()}
    b0, b1 = float(pz.values(huge)["b0"][0]), float(pz.values(huge)["b1"][0])
    assert b0 < hi["b0"][1] and b1 < hi["b1"][1]
    for b0, b1 in ((0.999 * hi["b0"][1], 0.999 * hi["b1"][1]), (0.999 * hi["b0"][1], 1.0),
                   (1.0, 0.999 * hi["b1"][1])):
        validate(sc.replace(gains=sc.gains.replace(b0=b0, b1=b1)))
    with pytest.raises(TuningError, match="strictly inside its bounds"):
        parametrize("b0", sc.replace(gains=sc.gains.replace(b0=7e6)))
    # A bound given on one side keeps the stable bound on the other.
    lo_only = parametrize("b1", sc, bounds={"b1": (10.0, None)})
    assert (lo_only.specs[0].lower, lo_only.specs[0].upper) == (10.0, hi["b1"][1])
    # The grid-search baseline's (n, 1) form sets a scalar gain.
    batched = jaxvs.sim.batch.broadcast(sc.gains, 3)
    np.testing.assert_array_equal(set_diagonal(batched, "b0", [[1.0], [2.0], [3.0]]).b0,
                                  [1.0, 2.0, 3.0])
    # A noisy batch needs a noise seed (it would otherwise be masked as invalid input).
    with pytest.raises(TuningError, match="noise_seed"):
        BatchObjective(pz, sc, Objective(horizon=HORIZON))
    assert rollout.TRACE_COUNT[0] == traces


def _settings():
    base = jaxvs.realistic_scenario()
    pz = parametrize(SPEC, base, dtype=np.float32)
    obj = Objective(horizon=HORIZON, noise_seed=1)
    return base, pz, obj, plant_batch(base, 0, 2, 20.0)


@pytest.mark.slow
def test_a_gradient_step_changes_b0_and_b1():
    _, pz, obj, train = _settings()
    res = tune(train, parametrization=pz, objective=obj, iters=1, mode="auto", progress=False)
    assert res.mode == "forward" and res.history["n_masked"] == [0]
    assert res.history["grad_norm"][0] > 0
    for name in ("b0", "b1"):
        start, after = float(pz.init[name][0]), float(res.final_params[name][0])
        assert after != start, name
    # Adam's first step moves every parameter with a nonzero gradient by about lr.
    assert abs(float(res.final_params["b0"][0] - pz.init["b0"][0])) > 0.05


@pytest.mark.slow
def test_tune_realistic_main_writes_its_outputs(tmp_path):
    out = tmp_path / "tr"
    assert run_script("tune_realistic", [
        "--out", out, "--horizons", HORIZON, "--iters", "1", "--batch", "2", "--heldout", "2",
        "--eval-duration", "0.2", "--no-diagnose", "--no-progress",
        "--eval-control-updates", "rk4"]) == 0
    for f in ("summary.json", "tuned_gains.json", "loss_history.csv",
              "tune_realistic_before_after.png", "tune_realistic_loss.png"):
        assert (out / f).stat().st_size > 0, f
    s = json.loads((out / "summary.json").read_text())
    assert set(s["table"]) == {"paper", "tuned", "paper_slow_filter"}
    for row in s["table"].values():
        assert row["n_heldout"] == 2 and row["n_failed"] >= 0
        assert np.isfinite(row["objective"])
        assert set(row["gains"]) == set(SPEC.split(","))
    assert s["table"]["paper"]["gains"]["b0"] == 4e4
    assert s["table_by_form"] == {"rk4": s["table"]} and s["diagnosis"] is None
    st = s["stages"][0]
    assert st["final"]["b0"] != st["start"]["b0"] and st["final"]["b1"] != st["start"]["b1"]
    tuned = json.loads((out / "tuned_gains.json").read_text())
    # every gain by its short name, as before the law's gains moved to Scenario.controller
    assert list(tuned) == ["Lambda", "K", "Gamma", "L", "Mm", "Bb", "Kk", "b0", "b1"]
    assert s["tuned_scalars"] == 12


@pytest.mark.slow
def test_groups_of_batches_with_other_static_fields_average_their_objectives():
    """The objective over groups (the same plants under two update forms) is the mean of the
    groups' batch objectives and its gradient the mean of their gradients; each group is
    compiled once (a second evaluation traces nothing)."""
    base = jaxvs.realistic_scenario(duration=0.05)
    pz = parametrize("b0,Kk", base, dtype=np.float32)
    obj = Objective(noise_seed=3)
    train = plant_batch(base, 0, 2, 20.0)
    groups = staged.with_forms(train, ("rk4", "euler"))
    assert [g.control_update for g in groups] == ["rk4", "euler"]
    params = {k: v + 0.1 for k, v in pz.init.items()}
    one = [BatchObjective(pz, g, obj, mode="forward").value_and_grad(params) for g in groups]
    both = BatchObjective(pz, groups, obj, mode="forward")
    assert both.n == 4 and len(both.groups) == 2
    traces = rollout.TRACE_COUNT[0]
    val, grad, info = both.value_and_grad(params)
    assert rollout.TRACE_COUNT[0] == traces  # the groups' programs are those compiled above
    np.testing.assert_allclose(float(val), (float(one[0][0]) + float(one[1][0])) / 2,
                               rtol=1e-6)
    for k in grad:
        np.testing.assert_allclose(np.asarray(grad[k]),
                                   (np.asarray(one[0][1][k]) + np.asarray(one[1][1][k])) / 2,
                                   rtol=1e-5, atol=1e-9)
    assert float(one[0][0]) != float(one[1][0])  # the forms are different programs
    assert np.shape(info["J"]) == (4,) and int(info["n_masked"]) == 0
    ev = evaluate(params, groups, obj, pz)
    assert ev["n_runs"] == 4 and len(ev["groups"]) == 2
    np.testing.assert_allclose(ev["objective"], float(val), rtol=1e-6)
    res = tune(groups, parametrization=pz, objective=obj, iters=1, mode="forward",
               progress=False)
    assert res.n_simulations == 4 and res.history["loss"][0] == pytest.approx(
        float(both.value(pz.init)[0]), rel=1e-6)
    with pytest.raises(TuningError, match="mixes batched and unbatched"):
        BatchObjective(pz, [train, base], obj)
    with pytest.raises(jaxvs.ScenarioError, match="control_update rk5: the update form must be"):
        staged.with_forms(train, ("rk5",))
    with pytest.raises(jaxvs.ScenarioError, match="runs the continuous loop"):
        staged.with_forms(jaxvs.paper_scenario(duration=0.05), ("euler",))


def test_heldout_table_and_the_cost_of_tuning_over_the_forms():
    obj = Objective(horizon=1.0)
    m = jaxvs.Metrics(**{k: np.array(v, np.float64) for k, v in dict(
        ise=[10.0, 100.0, 200.0, 1.0], effort=[0.0, 1000.0, 1000.0, 0.0],
        zone_penalty=[0.0, 0.0, 0.0, 0.0], max_err=[1.0, 2.0, 3.0, np.nan],
        max_tau=[5.0, 6.0, 7.0, 8.0], min_clearance=[0.1, 0.2, 0.3, 0.0],
        status=[0, 0, 0, 16], t_fail=[np.inf, np.inf, np.inf, 0.5],
        param_error=[0.0] * 4).items()
        if k in jaxvs.Metrics.__dataclass_fields__})
    t = staged.heldout_table(obj, m)  # run 0 is the nominal plant
    assert t["n_heldout"] == 3 and t["n_failed"] == 1
    # (J of runs 1, 2: 0.1 + 1, 0.2 + 1) averaged over the 2 valid runs + 100 * 1/3 masked
    assert t["objective"] == pytest.approx((1.1 + 1.2) / 2 + 100.0 / 3)
    assert t["ise"]["median"] == 150.0 and t["nominal"]["ise"] == 10.0
    assert t["t_fail"] == [0.5] and t["failure_reasons"] == {"object out of the camera's view": 1}
    cost = staged.forms_cost({"rk4": {"tuned": {"objective": 1.0},
                                      "tuned_all_forms": {"objective": 1.5}},
                              "euler": {"tuned": {"objective": 3.0},
                                        "tuned_all_forms": {"objective": 2.0}}})
    assert cost["objective_difference"] == {"rk4": 0.5, "euler": -1.0}
    assert cost["mean_objective_difference"] == -0.25


@pytest.mark.slow
def test_tune_realistic_under_one_form_over_two_forms_and_its_diagnosis(tmp_path):
    """--control-update rk4_held tunes under that form; --tune-control-updates rk4_held,euler
    also over both at once (with its cost); the gain sets are evaluated under the
    --eval-control-updates forms on the same held-out plants, and the diagnosis runs under
    each --diagnose-control-updates form. The joint tuning's rk4_held group is the single
    form's batch, so that its value and gradient programs are those already compiled (the
    test compiled two programs fewer than over rk4,euler; docs/development.md)."""
    out = tmp_path / "tr"
    assert run_script("tune_realistic", [
        "--out", out, "--horizons", "0.05", "--iters", "1", "--batch", "1", "--heldout", "1",
        "--eval-duration", "0.1", "--no-progress", "--tune", "b0,b1", "--slow-filter", "none",
        "--control-update", "rk4_held", "--tune-control-updates", "rk4_held,euler",
        "--eval-control-updates", "rk4_held,euler",
        "--diagnose-control-updates", "rk4_held,euler"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["control_update"] == "rk4_held" and "rk4_held" in s["scenario"]
    assert list(s["table_by_form"]) == ["rk4_held", "euler"]
    assert s["table"] == s["table_by_form"]["rk4_held"]
    for table in s["table_by_form"].values():
        assert set(table) == {"paper", "tuned", "tuned_all_forms"}
    assert s["table_by_form"]["rk4_held"]["paper"] != s["table_by_form"]["euler"]["paper"]
    joint = s["tune_all_forms"]
    assert joint["control_updates"] == ["rk4_held", "euler"] and len(joint["stages"]) == 1
    cost = joint["cost"]["objective_difference"]
    assert set(cost) == {"rk4_held", "euler"}
    for form, d in cost.items():
        t = s["table_by_form"][form]
        assert d == pytest.approx(t["tuned_all_forms"]["objective"] - t["tuned"]["objective"])
    assert set(s["diagnosis_by_form"]) == {"rk4_held", "euler"}
    assert s["diagnosis"] == s["diagnosis_by_form"]["rk4_held"]
    assert [d["run"] for d in s["diagnosis"]] == list(staged.DIAGNOSES)
    for f in ("loss_history_all_forms.csv", "tuned_gains_all_forms.json"):
        assert (out / f).stat().st_size > 0
