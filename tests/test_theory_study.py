"""The statistics and the sweep of the Section 5 check (jaxvs.analysis.theory_study,
sweeps/theory_check.py): each statistic against values worked out by hand, the sweep's
points and gains, and a tiny sweep end to end."""

import numpy as np
import pytest

import jaxvs
from jaxvs import studies
from jaxvs.analysis import theory_study as ts


def test_stats_leave_out_what_is_not_finite():
    s = ts.stats([1.0, 2.0, np.nan, 3.0, np.inf, 4.0])
    assert s["n"] == 4 and s["median"] == 2.5 and (s["min"], s["max"]) == (1.0, 4.0)
    assert s["p05"] == pytest.approx(1.15) and s["p95"] == pytest.approx(3.85)
    assert ts.stats([np.nan]) == dict(n=0, median=None, min=None, max=None)


def test_orders_spearman_and_loglog_slope():
    np.testing.assert_allclose(ts.orders([100.0, 10.0, -1.0, 5.0], [1.0, 10.0, 1.0, np.nan]),
                               [2.0, 0.0, np.nan, np.nan])
    assert ts.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert ts.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (0, 1, 2, 3) against (0, 2, 1, 3): 1 - 6 * 2 / (4 * 15) = 0.8
    assert ts.spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert ts.spearman([1, 2], [1, 2]) is None
    assert ts.spearman([1, 2, np.nan, 3], [3, 2, 1, np.nan]) is None  # 2 finite pairs
    x = np.array([1e-3, 2e-3, 4e-3])
    assert ts.loglog_slope(x, 7.0 * x ** 4) == pytest.approx(4.0)
    assert ts.loglog_slope([1.0, 1.0], [1.0, 2.0]) is None
    assert ts.loglog_slope([1.0, 2.0, 3.0], [1.0, -1.0, np.nan]) is None


def test_point_report_counts_failures_and_violations():
    s = {k: np.array([1.0, 10.0, 100.0]) for k in
         ("V_late", "V_nu_late", "envelope_late", "envelope_late_restart", "ultimate",
          "ultimate_restart", "e_late", "e_bound", "e_bound_restart", "frac_violated_restart",
          "frac_eq30_violated")}
    s["ultimate"] = np.array([10.0, 1000.0, 1.0])
    s["violated"] = np.array([True, False, True])
    s["frac_violated_restart"] = np.array([0.0, 0.5, 0.0])
    rep = ts.point_report(s, np.array([False, False, True]))
    assert rep["runs_failed"] == 1 and rep["runs_violated"] == 1
    assert rep["fraction_runs_violated"] == 0.5 and rep["fraction_runs_violated_restart"] == 0.5
    assert rep["orders_V_ultimate"]["median"] == pytest.approx(1.5)  # orders 1 and 2
    assert rep["V_late"]["n"] == 2 and rep["V_late"]["max"] == 10.0


@pytest.mark.slow
def test_sweep_points_and_their_gains():
    pts = ts.sweep_points()
    labels = [p[0] for p in pts]
    assert labels[0] == "nominal" and len(pts) == 1 + 3 + 2 + 3
    assert "K=100" not in labels and "w=50" in labels
    plants = studies.plant_model().sample(jaxvs.paper_scenario(duration=5.0, dtype="float64"),
                                          0, np.arange(3))
    b = ts.with_gains(plants, {"K": 50.0, "Lambda": 7.5, "w": 100.0})
    np.testing.assert_array_equal(b.controller.K, [50.0 * np.eye(2)] * 3)
    np.testing.assert_array_equal(b.controller.Lambda, [7.5 * np.eye(2)] * 3)
    np.testing.assert_array_equal(b.gains.b0, [1e4] * 3)
    np.testing.assert_array_equal(b.gains.b1, [200.0] * 3)
    np.testing.assert_array_equal(b.plant.m1, plants.plant.m1)
    with pytest.raises(jaxvs.TheoryError, match="sweep point nominal: the Section 5 checks "
                                                "cover the continuous, ideal loop"):
        ts.sweep_batches(jaxvs.realistic_scenario(duration=5.0, dtype="float64"),
                         studies.plant_model(), 2)


@pytest.mark.slow
def test_a_tiny_sweep_reports_every_point_and_trend(tmp_path):
    import json

    base = jaxvs.paper_scenario(duration=4.2, dt=ts.DT, dtype="float64")
    sweep = ts.theory_sweep(base, studies.plant_model(), 2, save_every=10, progress=False)
    assert [p[0] for p in sweep.points] == [p[0] for p in ts.sweep_points()]
    assert sweep.scaling["order"] > 3  # the eq. (21) residual falls like dt^4
    rep = sweep.report()
    assert set(rep) == {p[0] for p in ts.sweep_points()}
    assert rep["nominal"]["V_late"]["n"] + rep["nominal"]["runs_failed"] == 2
    tr = sweep.trends()
    assert tr["K"]["values"] == list(ts.K_VALUES) and tr["w"]["values"] == list(ts.W_VALUES)
    sweep.write(tmp_path, run_info={"x": 1})
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["config"]["runs"] == 2 and s["run_info"] == {"x": 1}
    with np.load(tmp_path / "runs.npz") as z:
        assert z["V_late"].shape == (len(ts.sweep_points()), 2)
