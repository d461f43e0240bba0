"""Studies, grids, tuning and sensitivity on a planar n-link arm (docs/model.md §14): the
addressing of the arm's leaves (``plant.m[2]``, ``K[2]``, ``Gamma[8]``) with the shapes of the
base scenario, its refusals, and tiny runs of every study on the three-link preset, each
checked against single :func:`jaxvs.simulate` runs of the same scenarios.

Tolerances (float64):
- BATCH_RTOL = 1e-12: a study's batch runs the same operations as single runs; XLA may fuse
  them differently (a few ulps, carried over a short run), as in tests/test_nlink.py.
"""

import json

import numpy as np
import pytest
from helpers import run_script

import jaxvs
from jaxvs import presets, studies, tuning
from jaxvs.analysis import sensitivity as sens
from jaxvs.analysis import sensitivity_study
from jaxvs.errors import StudyError, UncertaintyError
from jaxvs.model.workspace import end_effector, start_clearance
from jaxvs.plots import paper as paper_plots
from jaxvs.sim.batch import take
from jaxvs.studies.axes import axis_targets, get_value, parse_axis_name, set_axis, set_value
from jaxvs.studies.uncertainty import Normal, UncertaintyModel, Uniform

BATCH_RTOL = 1e-12


def three_link(**changes):
    return jaxvs.three_link_scenario(dtype="float64", **changes)


def leaves(sc):
    """``{dotted name: value}`` of every array leaf (float64 NumPy)."""
    from jaxvs.sim.scenario import _field_values

    return {k: np.asarray(v, np.float64) for k, v in _field_values(sc)}


def changed(batch, base):
    """The leaves of ``batch`` (leading run axis) that differ from ``base`` in some run."""
    b = leaves(base)
    return sorted(k for k, v in leaves(batch).items()
                  if not np.array_equal(v, np.broadcast_to(b[k], v.shape)))


# --- addressing: no simulation ------------------------------------------------------------------

def test_the_arms_leaves_are_axes_by_name_and_entry():
    sc = three_link()
    assert parse_axis_name("plant.m[2]", sc) == ("plant.m", 2)
    assert axis_targets("plant.m", sc) == [("plant.m", 0), ("plant.m", 1), ("plant.m", 2)]
    assert axis_targets("K", sc) == [("controller.K", j) for j in range(3)]
    assert axis_targets("Gamma[8]", sc) == [("controller.Gamma", 8)]
    assert axis_targets("q0[2]", sc) == [("q0", 2)]
    assert axis_targets("plant.gravity", sc) == [("plant.gravity", None)]
    assert studies.parse_gain_name("K[2]", sc) == ("controller.K", 2)
    # the paper's names and sizes without a scenario, or with the paper's
    assert axis_targets("K") == axis_targets("K", jaxvs.paper_scenario()) == [
        ("controller.K", 0), ("controller.K", 1)]
    assert get_value(sc, "plant.m[2]") == 2.5 and get_value(sc, "gains.K[1]") == 100.0
    out = set_value(sc, "gains.Gamma[8]", 2.0).controller.Gamma
    assert out[8, 8] == 2.0 and np.count_nonzero(out - sc.controller.Gamma) == 1


@pytest.mark.parametrize("name, base, message", [
    ("plant.m[3]", "arm", r"index 3 out of range for plant\.m \(size 3: indices 0 to 2\)"),
    ("K[3]", "arm", r"index 3 out of range for controller\.K \(size 3: indices 0 to 2\)"),
    ("Gamma[9]", "arm", r"index 9 out of range for controller\.Gamma \(size 9: indices 0 to "
                        r"8\)"),
    ("plant.gravity[0]", "arm", r"plant\.gravity is a scalar and takes no index"),
    ("plant.m1", "arm", r"unknown field name 'plant\.m1'.*plant\.m1 is a field of the paper's "
                        r"2-link Plant: this scenario's plant is a 3-link PlanarArm"),
    ("plant.m", "paper", r"unknown field name 'plant\.m'.*plant\.m is a field of a planar "
                         r"n-link arm"),
    ("plant.m[2]", None, r"unknown field name 'plant\.m\[2\]'"),
    ("q0[2]", "paper", r"index 2 out of range for q0 \(size 2: indices 0 to 1\)"),
])
def test_an_axis_the_scenario_does_not_have_is_named_with_its_range(name, base, message):
    sc = {"arm": three_link(), "paper": jaxvs.paper_scenario(), None: None}[base]
    with pytest.raises(StudyError, match=message):
        parse_axis_name(name, sc)


def test_set_axis_sets_one_entry_of_the_arm_and_nothing_else():
    sc = three_link()
    batch = studies.constant_build(sc)(np.arange(3))
    out = set_axis(batch, "plant.m[2]", [2.0, 3.0, 4.0])
    np.testing.assert_array_equal(out.plant.m, [[23.9, 6.0, 2.0], [23.9, 6.0, 3.0],
                                                [23.9, 6.0, 4.0]])
    assert changed(out, sc) == ["plant.m"]
    out = set_axis(batch, "K", [50.0, 60.0, 70.0])
    np.testing.assert_array_equal(out.controller.K[1], 60.0 * np.eye(3))
    out = set_axis(batch, "Gamma[4]", [1.0, 2.0, 3.0])
    assert changed(out, sc) == ["controller.Gamma"]
    np.testing.assert_array_equal(out.controller.Gamma[:, 4, 4], [1.0, 2.0, 3.0])


def test_uncertainty_models_take_the_arms_fields_and_entries():
    sc = three_link()
    m = UncertaintyModel({"plant.m[2]": Uniform(20), "q0": Normal(0.01)})
    assert m.dimension_labels(sc) == ["plant.m[2]", "q0[0]", "q0[1]", "q0[2]"]
    b = m.sample(sc, 0, np.arange(8))
    assert changed(b, sc) == ["plant.m", "q0"]
    np.testing.assert_array_equal(b.plant.m[:, :2], np.broadcast_to([23.9, 6.0], (8, 2)))
    assert np.all(np.abs(b.plant.m[:, 2] / 2.5 - 1) <= 0.2) and np.ptp(b.plant.m[:, 2]) > 0
    # a run's draw is keyed by run and name: the same in any batch
    np.testing.assert_array_equal(m.sample(sc, 0, [5]).plant.m[0], b.plant.m[5])
    # designs count the arm's dimensions
    sob = UncertaintyModel(m.dists, design="sobol", n_design=8)
    assert sob.design_points(0, base=sc).shape == (8, 4)
    assert sob.describe(sc)["design"]["dimensions"] == m.dimension_labels(sc)


@pytest.mark.parametrize("dists, message", [
    ({"plant.m1": Uniform(20)}, r"plant\.m1: not a field of this scenario .*plant\.m1 is a "
                                r"field of the paper's 2-link Plant"),
    ({"plant.m[3]": Uniform(20)}, r"plant\.m\[3\]: index 3 out of range for plant\.m \(size 3: "
                                  r"indices 0 to 2\)"),
    ({"plant.gravity[0]": Uniform(20)}, r"plant\.gravity is a scalar and takes no index"),
    ({"q0": Normal(np.ones(2))}, r"q0: Normal std of shape \(2,\) does not fit the field shape "
                                 r"\(3,\)"),
])
def test_the_model_refuses_what_the_arm_does_not_have(dists, message):
    with pytest.raises(UncertaintyError, match=message):
        UncertaintyModel(dists).check_shapes(three_link())


def test_a_field_and_its_entry_or_an_unknown_field_are_refused_at_construction():
    with pytest.raises(UncertaintyError, match=r"samples plant\.m and its entry 'plant\.m\[2\]'"):
        UncertaintyModel({"plant.m": Uniform(10), "plant.m[2]": Uniform(20)})
    with pytest.raises(UncertaintyError, match=r"unknown scenario field 'plant\.mass'.*on a "
                                               r"planar arm"):
        UncertaintyModel({"plant.mass": Uniform(10)})
    with pytest.raises(UncertaintyError, match=r"plant\.m: not a field of this scenario.*"
                                               r"planar n-link arm"):
        UncertaintyModel({"plant.m": Uniform(10)}).check_shapes(jaxvs.paper_scenario())


@pytest.mark.slow
def test_the_default_models_of_the_arm_are_the_papers_in_its_fields():
    sc = three_link()
    d = studies.default_model(base=sc)
    paper = studies.default_model()
    arm_plant = {"plant.m", "plant.lc", "plant.I"}
    paper_plant = {f"plant.{k}" for k in ("m1", "m2", "lc1", "lc2", "I1", "I2")}
    assert set(d.dists) == (set(paper.dists) - paper_plant) | arm_plant
    assert d.start_margin == paper.start_margin
    theta = np.asarray(jaxvs.theta_from_plant(sc.plant), np.float64)
    np.testing.assert_allclose(d.dists["theta_hat0"].low, 0.6 * theta, rtol=1e-15)
    b = d.sample(sc, 0, np.arange(16))
    assert b.q0.shape == (16, 3) and b.controller.theta_hat0.shape == (16, 9)
    assert np.all(start_clearance(b) >= float(sc.obstacle.r) + 0.005)
    assert studies.default_model(base=jaxvs.paper_scenario()).describe() == paper.describe()
    assert studies.default_model_text(sc) == studies.default_model_text(arm=True)
    assert "plant.m, plant.lc, plant.I" in studies.default_model_text(sc)
    p = studies.plant_batch(sc, 0, 4)
    assert changed(p, sc) == ["plant.I", "plant.lc", "plant.m"]
    assert set(studies.plant_model(base=sc).dists) == arm_plant | {"plant.payload"}


def test_a_grid_axis_on_a_field_the_model_samples_is_refused():
    sc = three_link()
    with pytest.raises(StudyError, match=r"grid axis 'plant\.m\[2\]' sets plant\.m, which the "
                                         r"uncertainty model samples"):
        studies.GainGrid(sc, {"plant.m[2]": [2.0]}, model=studies.default_model(base=sc),
                         mc_runs=2)
    with pytest.raises(StudyError, match=r"index 3 out of range for gains\.Kk \(size 2"):
        studies.GainGrid(sc, {"Kk[3]": [1.0]})
    # one entry sampled, another on the axis: both stand
    studies.GainGrid(sc, {"plant.m[2]": [2.0]}, model=UncertaintyModel(
        {"plant.m[0]": Uniform(5)}), mc_runs=2)


def test_the_tuners_parametrisation_takes_the_arms_sizes():
    sc = three_link()
    pz = tuning.parametrize("Lambda,K,Gamma,b0", sc)
    assert pz.sizes == (("Lambda", 2), ("K", 3), ("Gamma", 9), ("b0", 1))
    assert {k: v.shape for k, v in pz.init.items()} == {"Lambda": (2,), "K": (3,),
                                                        "Gamma": (9,), "b0": (1,)}
    g = pz.apply(pz.init, sc)
    for k in ("Lambda", "K", "Gamma", "b0"):
        np.testing.assert_allclose(np.asarray(get_value(g, k)), get_value(sc, k), rtol=1e-6)
    shared = tuning.parametrize("K", sc, shared=True)
    assert shared.values(shared.init)["K"].shape == (3,)
    assert pz != tuning.parametrize("Lambda,K,Gamma,b0")  # the paper's sizes: another program
    np.testing.assert_array_equal(
        np.asarray(pz.params_from_values({"Lambda": 15.0, "K": [1.0, 2.0, 3.0], "Gamma": 0.9,
                                          "b0": 4e4})["K"]), np.log([1.0, 2.0, 3.0]))


def test_the_paper_figures_draw_the_arms_links():
    sc = three_link()
    q = np.asarray(sc.q0)
    pts = paper_plots.joint_positions(sc.plant, q)
    np.testing.assert_allclose(pts[-1], end_effector(sc.plant, q),
                               rtol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), sc.plant.l,
                               rtol=1e-14)
    paper = jaxvs.paper_scenario()
    np.testing.assert_allclose(paper_plots.joint_positions(paper.plant, paper.q0)[-1],
                               end_effector(paper.plant, paper.q0))
    assert paper_plots.theta_labels(7) == paper_plots.THETA_LABELS
    assert paper_plots.theta_labels(9)[6:] == (r"$m_3 l_{c3}^2 + I_3$", r"$m_3 l_{c3}$",
                                               r"$m_3$")


def test_the_realistic_hardware_is_refused_on_the_arm():
    with pytest.raises(jaxvs.ScenarioError, match=r"the realistic hardware .* planar 3-link "
                                                  r"arm"):
        presets.with_hardware(three_link())
    with pytest.raises(StudyError, match=r"realistic preset's hardware .* give the paper "
                                         r"preset alone"):
        sensitivity_study.preset("realistic", task=jaxvs.three_link_scenario, duration=0.1)
    base, model, text = sensitivity_study.preset("paper", task=jaxvs.three_link_scenario,
                                                 duration=0.1)
    assert "plant.m" in model.dists and "arm_default_model" in text
    assert presets.make_scenario("three_link").plant.n == 3


# --- tiny studies, checked against single runs ----------------------------------------------------

def _single(sc):
    return jaxvs.simulate(sc, save_every=0).metrics


@pytest.mark.slow
def test_monte_carlo_and_grid_on_plant_m2_equal_single_runs():
    """A Monte Carlo with ``plant.m[2]`` as its one uncertain quantity and a grid over
    ``plant.m[2]`` x ``K[2]``: the batch varies that entry (and K's) only, and every run's
    metrics are those of jaxvs.simulate on the same scenario."""
    sc = three_link(duration=0.05)
    mc, res = studies.monte_carlo(sc, {"plant.m[2]": Uniform(20)}, 4, chunk=4, progress=False)
    batch = mc.build(np.arange(4))
    assert changed(batch, sc) == ["plant.m"]
    assert np.unique(batch.plant.m[:, 2]).size == 4
    assert res.config["uncertainty"] == {"plant.m[2]": {"dist": "Uniform", "percent": 20,
                                                        "low": None, "high": None}}
    grid, gres = studies.gain_grid(sc, {"plant.m[2]": [2.0, 3.0], "K[2]": [50.0, 100.0]},
                                   chunk=4, progress=False)
    gbatch = grid.build(np.arange(4))
    assert changed(gbatch, sc) == ["controller.K", "plant.m"]
    np.testing.assert_array_equal(gbatch.plant.m[:, 2], [2.0, 2.0, 3.0, 3.0])
    np.testing.assert_array_equal(gbatch.controller.K[:, 2, 2], [50.0, 100.0, 50.0, 100.0])
    np.testing.assert_array_equal(gbatch.controller.K[:, :2, :2], np.broadcast_to(
        100.0 * np.eye(2), (4, 2, 2)))
    for b, r in ((batch, res), (gbatch, gres)):
        for i in range(4):
            one = _single(take(b, i))
            assert int(one.status) == int(r.metrics["status"][i]) == 0
            for k in ("ise", "effort", "max_tau", "min_clearance"):
                np.testing.assert_allclose(r.metrics[k][i], float(getattr(one, k)),
                                           rtol=BATCH_RTOL)
    assert res.metrics["ise"].std() > 0 and gres.metrics["max_tau"].std() > 0


@pytest.mark.slow
def test_tuning_the_arms_gains_lowers_the_objective():
    """Three Adam steps on K (3 entries) and Gamma (9) of two Monte Carlo arms over 0.3 s:
    the gradient is finite, the loss decreases step by step, m1's entry of Gamma (a zero
    column of Y, docs/model.md §14) keeps its value."""
    sc = jaxvs.three_link_scenario(duration=0.3)
    batch = tuning.plant_batch(sc, 0, 2)
    res = tuning.tune(batch, "K,Gamma", tuning.Objective(horizon=0.3), iters=3, lr=0.1,
                      progress=False)
    h = res.history
    assert np.all(np.isfinite(h["grad_norm"])) and min(h["grad_norm"]) > 0
    assert h["n_masked"] == [0, 0, 0]
    assert h["loss"][2] < h["loss"][1] < h["loss"][0]
    assert len(res.gains["K"]) == 3 and len(res.gains["Gamma"]) == 9
    assert res.gains["Gamma"][2] == pytest.approx(0.9, rel=1e-6)
    g = res.tuned_gains(sc)
    assert np.asarray(g["K"]).shape == (3, 3) and np.asarray(g["Gamma"]).shape == (9, 9)
    assert res.tuned_gains()["K"] == pytest.approx(g["K"])  # the tuned run's own base


@pytest.mark.slow
def test_sensitivity_on_the_arm():
    """Exact gradients of the metrics with respect to plant.m[2] and the three q0 entries on
    two runs, checked against a central difference of single runs, and a Sobol' study of
    2 base samples (12 runs)."""
    sc = three_link(duration=0.05)
    model = UncertaintyModel({"plant.m[2]": Uniform(20), "q0": Normal(0.01)})
    loc = sens.local_sensitivities(sc, model, 2, chunk=2, progress=False)
    assert loc.inputs == ["plant.m[2]", "q0[0]", "q0[1]", "q0[2]"]
    assert loc.jac.shape == (2, len(sens.GRADIENT_METRICS), 4)
    assert np.all(np.isfinite(loc.jac)) and np.all(loc.status == 0)
    run0 = take(studies.MonteCarlo(sc, model).build(np.arange(1)), 0)
    h = 1e-5 * float(run0.plant.m[2])
    up, dn = (_single(set_value(run0, "plant.m[2]", float(run0.plant.m[2]) + s))
              for s in (h, -h))
    k = sens.GRADIENT_METRICS.index("effort")
    np.testing.assert_allclose(loc.jac[0, k, 0], (float(up.effort) - float(dn.effort)) / (2 * h),
                               rtol=1e-5)
    sob = sens.sobol_study(sc, model, 2, chunk=12, progress=False, n_resamples=9)
    assert sob.indices.inputs == loc.inputs and sob.indices.n_evaluations == 12


# --- the command lines --------------------------------------------------------------------------

@pytest.mark.slow
def test_jaxvs_paper_runs_the_three_link_preset_and_writes_its_figures(tmp_path, capsys):
    from jaxvs.cli.paper import main

    out = tmp_path / "p3"
    assert main(["paper", "--scenario", "three_link", "--out", str(out), "--duration", "1",
                 "--save-every", "50"]) == 0
    assert "three_link scenario" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["metrics"]["status"] == 0 and len(m["theta_hat_final"]) == 9
    assert m["config"]["plant.m"] == [23.9, 6.0, 2.5]
    for f in ("fig2_path.png", "fig3_image_error.png", "fig4_parameters.png",
              "fig5_parameters.png", "torques.png"):
        assert (out / f).stat().st_size > 10_000, f
    traj = np.load(out / "trajectory.npz")
    assert traj["tau"].shape[-1] == 3 and traj["q"].shape[-1] == 3


@pytest.mark.slow
def test_the_study_scripts_run_the_three_link_preset(tmp_path):
    """monte_carlo.py and gain_grid.py with --scenario three_link: the arm's default model and
    a grid over plant.m[2] and K[2], their files and figures."""
    common = ["--host-devices", "1", "--duration", "0.05", "--chunk", "4", "--check-step", "0",
              "--no-progress", "--scenario", "three_link"]
    out = tmp_path / "mc"
    assert run_script("monte_carlo", common + ["--runs", "4", "--worst", "1", "--save-every",
                                               "10", "--out", str(out)]) == 0
    cfg = json.loads((out / "study_config.json").read_text())
    assert {"plant.m", "plant.lc", "plant.I"} <= set(cfg["uncertainty"])
    header = (out / "runs.csv").read_text().splitlines()[0].split(",")
    assert {"plant.m[2]", "q0[2]", "theta_hat0[8]"} <= set(header)
    assert (out / "monte_carlo_worst.png").exists() and (out / "monte_carlo_ecdf.png").exists()
    out = tmp_path / "grid"
    assert run_script("gain_grid", common + ["--axis", "plant.m[2]=2,3", "--axis", "K[2]=50,100",
                                             "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_points"] == 4 and s["axes"] == {"plant.m[2]": [2.0, 3.0], "K[2]": [50.0, 100.0]}
    assert (out / "gain_grid_heatmap.png").exists()
