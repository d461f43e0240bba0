"""What the scripts print and write, from the library (jaxvs.studies.reports,
jaxvs.tuning.report): counts in words, the headline divergence figure, a grid point in
words, the step-check record, the loss history's rows and the gains as JSON."""

import math

import numpy as np
import pytest

import jaxvs
from jaxvs.studies import reports
from jaxvs.studies.failures import Failures
from jaxvs.tuning import report


def test_counts_headline_and_points_in_words():
    assert reports.plural(1, "run") == "1 run" and reports.plural(53, "run") == "53 runs"
    assert reports.plural(2, "has", "have") == "2 have"
    s = {"frac_controller_divergence": 0.1, "frac_diverged": 0.3}
    assert reports.headline(s, 4) == {"frac_divergence": 0.1, "step_checked": True,
                                      "what": "controller divergence (still fails at dt/4)"}
    assert reports.headline(s, 0)["frac_divergence"] == 0.3
    assert reports.format_point({"Lambda": 79.61, "K": math.nan}, ["Lambda", "K"]) == \
        "Lambda=79.61, K=base"


def test_the_step_check_record_of_a_monte_carlo_study():
    f = Failures(classes=np.array(["ok", "step_limited", "controller_divergence"]),
                 start_clearance=np.zeros(3), started_in_zone=np.zeros(3, bool),
                 reach_margin=np.full(3, np.nan), factor=4, checked=np.array([1, 2]),
                 fine={"status": np.array([0, 16])})
    rec, line = reports.step_check_record(f, 3, 1e-3)
    assert rec == {"factor": 4, "dt_fine": 2.5e-4, "diverged_runs": 2, "ok_at_fine_step": 1,
                   "frac_diverged_at_fine_step": 1 / 3}
    assert line == ("step check: of the 2 runs that failed at dt = 0.001 s, 1 completes "
                    "without failure at dt/4")
    none = Failures(f.classes, f.start_clearance, f.started_in_zone, f.reach_margin, 0,
                    np.array([], np.int64), None)
    assert reports.step_check_record(none, 3, 1e-3) == (None, "")


def test_the_loss_history_and_the_gains_as_json():
    h = {"loss": [1.5, 1.25], "n_masked": [0, 1], "grad_norm": [0.5, 0.25], "lr": [0.1, 0.05]}
    assert report.history_rows(h) == ["0,1.5,0,0.5,0.1", "1,1.25,1,0.25,0.05"]
    assert report.history_rows(h, lead="2,6,")[1] == "2,6,1,1.25,1,0.25,0.05"
    sc = jaxvs.paper_scenario()
    g = report.gains_json(sc)  # the paper's gains by their short names, as tuned_gains.json
    assert list(g) == ["Lambda", "K", "Gamma", "L", "Mm", "Bb", "Kk", "b0", "b1"]
    assert g["K"] == (100.0 * np.eye(2)).tolist() and g["b0"] == 4e4
    assert report.diagonals(sc, ["K", "b1"]) == {"K": [100.0, 100.0], "b1": 400.0}
    # a gain set keyed by dotted names is written under the names the tuner was given
    pz = jaxvs.tuning.parametrize("controller.K,b0", sc)
    named = report.gains_json(pz.gain_set(pz.init, sc), pz.names)
    assert list(named) == ["Lambda", "controller.K", "Gamma", "L", "Mm", "Bb", "Kk", "b0", "b1"]
    assert report.diagonals(pz.gain_set(pz.init, sc), ["controller.K", "b0"]) == {
        "controller.K": pytest.approx([100.0, 100.0]), "b0": pytest.approx(4e4)}
    assert report.gains_json(jaxvs.Gains())["Kk"] == [30.0, 30.0]  # the filters' gains
    assert report.na(float("nan"), "8.3f") == "     n/a" and report.na(1.5, "5.1f") == "  1.5"


def test_a_tuned_gains_file_is_read_back_under_any_of_its_names(tmp_path):
    """tuned_gains.json ({"tuned": {name: value}}, short and dotted names as the tuner was
    given them) sets the same leaves when read back (the --gains files of camera_study.py);
    a name the scenario lacks is refused naming the file."""
    import json

    from jaxvs.studies.axes import read_gains

    sc = jaxvs.paper_scenario()
    pz = jaxvs.tuning.parametrize("controller.K,b0", sc)
    p = pz.params_from_values({"controller.K": [80.0, 120.0], "b0": 3e4})
    gains = report.gains_json(pz.gain_set(p, sc), pz.names)
    path = tmp_path / "tuned_gains.json"
    path.write_text(json.dumps({"tuned": gains, "paper": report.gains_json(sc)}))
    got = read_gains(path, sc)
    np.testing.assert_allclose(got.controller.K, np.diag([80.0, 120.0]), rtol=1e-6)
    assert float(got.gains.b0) == pytest.approx(3e4, rel=1e-6)
    np.testing.assert_array_equal(got.controller.Gamma, sc.controller.Gamma)
    path.write_text(json.dumps({"gains.K": [50.0, 60.0], "Kk[0]": 10.0}))  # diagonal, entry
    got = read_gains(path, sc)
    np.testing.assert_array_equal(got.controller.K, np.diag([50.0, 60.0]))
    np.testing.assert_array_equal(got.gains.Kk, [10.0, 30.0])
    path.write_text(json.dumps({"controller.Kd": [1.0, 2.0]}))
    with pytest.raises(jaxvs.StudyError, match=r"^--gains .*tuned_gains\.json: unknown field "
                                               r"name 'controller\.Kd': the control law "
                                               r"AdaptiveLaw has no leaf Kd"):
        read_gains(path, sc)
