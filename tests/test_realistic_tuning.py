"""Tuning the velocity filter (b0, b1) with the other gains under realistic_scenario(), and
sweeps/tune_realistic.py.

The gradient test and the script test use the same tuning settings (12 scalars, 2 plants,
0.1 s, forward mode), so the compiled value and gradient programs are shared."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import jaxvs
from jaxvs.sim import rollout
from jaxvs.studies.axes import set_diagonal
from jaxvs.sim.scenario import validate
from jaxvs.tuning import (TUNABLE, BatchObjective, Objective, TuningError, parametrize,
                          plant_batch, tune)
from jaxvs.tuning.parametrization import filter_bounds

ROOT = Path(__file__).resolve().parents[1]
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
    g = pz.apply(p, sc.gains)
    assert np.shape(g.b0) == () and float(g.b1) == pytest.approx(100.0, rel=1e-12)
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


def test_tune_realistic_main_writes_its_outputs(tmp_path):
    spec = importlib.util.spec_from_file_location("tune_realistic",
                                                  ROOT / "sweeps" / "tune_realistic.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "tr"
    summary = mod.main(["--out", str(out), "--horizons", str(HORIZON), "--iters", "1",
                        "--batch", "2", "--heldout", "2", "--eval-duration", "0.2",
                        "--no-diagnose", "--no-progress"])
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
    st = s["stages"][0]
    assert st["final"]["b0"] != st["start"]["b0"] and st["final"]["b1"] != st["start"]["b1"]
    tuned = json.loads((out / "tuned_gains.json").read_text())
    assert set(tuned) == set(jaxvs.Gains().__dataclass_fields__)
    assert summary["tuned_scalars"] == 12
