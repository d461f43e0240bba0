"""The controller comparison (jaxvs.studies.compare, sweeps/compare_controllers.py): the five
controllers x speeds x settings over one plant sample, resumable, its step check keyed by the
study's own noise, bad options refused before any simulation with a message naming the
option, and the realistic setting under several update forms on the same plants.

One tiny comparison (2 plants, 2 speeds, 1 s runs) is run once for the module; the other
tests reuse its folder and its compiled programs."""

import csv
import json

import numpy as np
import pytest
from helpers import run_script, set_tripwire

import jaxvs
from jaxvs import studies
from jaxvs.studies import compare

TINY = ["--runs", "2", "--speeds", "0.5,2", "--duration", "1", "--no-progress",
        "--host-devices", "1"]
N_ROWS = 5 * 2 * 2 * 2  # controllers x speeds x settings x plants


def _plan(settings=compare.SETTINGS, control_updates=("rk4",)):
    """The studies of the TINY options (as the script builds them)."""
    return dict(compare.make_studies(settings=settings, controllers=compare.CONTROLLERS,
                                     speeds=(0.5, 2.0), runs=2, seed=0,
                                     control_updates=control_updates, duration=1.0, dt=1e-3,
                                     dtype="float32"))


def _rows(folder):
    with open(folder / "runs.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "out"
    assert run_script("compare_controllers", [*TINY, "--out", out]) == 0
    return out


@pytest.mark.slow
def test_tiny_comparison_writes_every_controller_and_run(tiny):
    s = json.loads((tiny / "summary.json").read_text())
    assert list(s["controllers"]) == list(compare.CONTROLLERS)
    for name, per in s["controllers"].items():
        assert set(per) == {"description", "ideal", "realistic"}
        for setting in (per["ideal"], per["realistic"]):
            assert set(setting) == {"0.5", "2"}
            for e in setting.values():
                assert e["n_runs"] == 2 and 0.0 <= e["failure_rate"] <= 1.0
                assert set(e["failure_classes"]) == set(studies.FAILURE_CLASSES)
                if e["n_ok"]:
                    assert e["ise"]["median"] > 0 and e["max_tau"]["p95"] > 0
                    assert e["min_clearance"]["min"] <= e["min_clearance"]["median"]
    assert s["seed"] == 0 and s["version"] == jaxvs.__version__ and "run_info" in s
    assert set(s["studies"]) == {"ideal-adaptive-family", "ideal-ibvs",
                                 "realistic-adaptive-family", "realistic-ibvs"}
    rows = _rows(tiny)
    assert len(rows) == N_ROWS
    assert {r["failure_class"] for r in rows} <= {"ok", *studies.FAILURE_CLASSES}
    assert (tiny / "compare_controllers.png").stat().st_size > 0


@pytest.mark.slow
def test_every_controller_speed_and_setting_gets_the_same_plants(tiny):
    plants = {}
    for r in _rows(tiny):
        vals = tuple(float(r[f]) for f in compare.PLANT_FIELDS)
        plants.setdefault(r["run"], set()).add(vals)
    assert len(plants) == 2 and all(len(v) == 1 for v in plants.values())
    assert plants["0"] != plants["1"]
    # known_dynamics starts from the true plant's theta, the others from the nominal prior.
    st = _plan()["ideal-adaptive-family"]
    b = st.build(np.arange(st.n_runs))
    c, _, _ = st.decode(np.arange(st.n_runs))
    theta = np.asarray(jaxvs.theta_from_plant(b.plant))
    kd = c == st.controllers.index("known_dynamics")
    th0 = np.asarray(b.controller.theta_hat0)
    np.testing.assert_allclose(th0[kd], theta[kd], rtol=1e-6)
    np.testing.assert_array_equal(th0[~kd], np.broadcast_to(st.base.controller.theta_hat0,
                                                            th0[~kd].shape))
    assert np.all(np.asarray(b.controller.Gamma)[c == st.controllers.index("fixed_model")] == 0)


@pytest.mark.slow
def test_resume_loads_every_study_and_a_rerun_without_it_is_refused(tiny, monkeypatch):
    before = json.loads((tiny / "summary.json").read_text())
    assert run_script("compare_controllers", [*TINY, "--out", tiny, "--resume"]) == 0
    after = json.loads((tiny / "summary.json").read_text())
    assert after["controllers"] == before["controllers"]
    assert all(v["timings"]["chunks_run"] == 0 for v in after["studies"].values())
    set_tripwire(monkeypatch)
    assert run_script("compare_controllers", [*TINY, "--out", tiny]) == 2
    # another config cannot resume this folder
    assert run_script("compare_controllers", [*TINY, "--out", tiny, "--resume", "--seed", "1"]) == 2


@pytest.mark.slow
def test_step_check_keys_the_study_noise(tiny):
    """The step check re-runs chosen runs of a study with their own pixel noise (run_study's
    noise_index, as studies.step_check passes it): runs [3, 1] of the realistic IBVS study,
    re-run so at the study's own step, are its runs bit for bit; keyed by their position
    instead, run 3 draws run 0's noise and differs."""
    st = _plan()["realistic-ibvs"]
    with np.load(tiny / "realistic-ibvs" / "chunks" / "chunk_000000.npz") as z:
        assert list(z["indices"]) == list(range(st.n_runs))
        saved = {k: z[k] for k in z.files}
    runs = np.array([3, 1])

    def again(noise_index):
        return studies.run_study(lambda idx: st.build(runs[np.asarray(idx)]), runs.size,
                                 chunk=4, noise_seed=st.seed + 1, noise_index=noise_index,
                                 progress=False).metrics

    m = again(runs)
    for k in studies.METRIC_NAMES:
        np.testing.assert_array_equal(m[k], saved[k][runs], err_msg=k)
    other = again(None)
    assert other["ise"][0] != m["ise"][0] and other["ise"][1] == m["ise"][1]
    with pytest.raises(studies.StudyError, match="noise_index must be 2 integers"):
        studies.run_study(lambda idx: st.build(runs[np.asarray(idx)]), 2,
                          noise_seed=1, noise_index=[3.0, 1.0], progress=False)


BAD = [
    ["--runs", "0"], ["--speeds", "0,1"], ["--speeds", "a"], ["--speeds", ","],
    ["--speeds", "1,1.0"], ["--controllers", "pid"], ["--controllers", "ibvs,ibvs"],
    ["--settings", "lab"], ["--check-step", "1"], ["--duration", "-1"], ["--chunk", "0"],
    ["--set", "foo.bar=1"], ["--set", "path.omega=2"], ["--set", "gains.K=1,2,3"],
    ["--set", "gains.b0=diag:1"], ["--set", "gains.K=diag:1,2,3"],
    ["--set", "lab:sensor.latency=0"], ["--set", "gains.b0"],
    ["--set", "realistic:sensor.latency=0.5"],  # longer than the frame buffer
    ["--set", "ideal:sensor.latency=0.02"],     # needs a digital controller
    ["--dt", "0.0004"],                         # the 1 ms control period is no multiple
    ["--max-chunks", "-1"], ["--set", "frame_buffer=x"],
    ["--resume", "--overwrite"], ["--dtype", "float16"],
    ["--control-updates", "x"], ["--control-updates", "rk4,rk4"],
    ["--settings", "ideal", "--control-updates", "euler"], ["--set", "control_update=euler"],
    ["--scenario", "pattern"],
]


@pytest.mark.parametrize("bad", BAD, ids=[" ".join(b) for b in BAD])
def test_bad_options_exit_2_before_any_simulation(bad, tmp_path, monkeypatch):
    set_tripwire(monkeypatch)
    assert run_script("compare_controllers", [*TINY, "--out", tmp_path / "o", *bad]) == 2
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("*.npz"))


def test_out_must_be_a_folder(tmp_path, monkeypatch):
    set_tripwire(monkeypatch)
    f = tmp_path / "file"
    f.write_text("x")
    assert run_script("compare_controllers", [*TINY, "--out", f]) == 2


def test_the_five_controllers_are_instances_of_the_interface_grouped_by_structure():
    """The comparison runs the shipped laws as jaxvs.Controller instances: the paper's law and
    its three parameter presets are one family (AdaptiveLaw, one tree structure, one compiled
    program, stacked leaf by leaf), IBVS another; a subset keeps the family names."""
    sc = jaxvs.paper_scenario(duration=1.0)
    assert compare.families(sc) == {"adaptive-family": ("adaptive", "known_dynamics",
                                                        "fixed_model", "no_sigma_mod"),
                                    "ibvs": ("ibvs",)}
    assert compare.families(sc, ("ibvs", "fixed_model")) == {"adaptive-family": ("fixed_model",),
                                                            "ibvs": ("ibvs",)}
    plan = _plan(settings=("ideal",))
    fam, ibvs = plan["ideal-adaptive-family"], plan["ideal-ibvs"]
    law = fam.build(np.arange(fam.n_runs)).controller
    assert type(law) is jaxvs.AdaptiveLaw and np.shape(law.K) == (fam.n_runs, 2, 2)
    assert type(ibvs.build(np.arange(ibvs.n_runs)).controller) is jaxvs.IBVS
    for name in compare.CONTROLLERS:
        assert isinstance(compare.law_scenario(name, sc).controller, jaxvs.Controller)


def test_overrides_and_the_update_forms_build_the_intended_studies():
    """--set parses into fields of the settings it names; --control-updates makes a setting
    per form of the realistic setting (realistic for rk4, realistic-FORM), each with its
    form and otherwise the same base, on the same plants."""
    o = compare.parse_override("realistic:sensor.latency=0")
    assert o[:2] == (("realistic",), "sensor.latency") and float(o[2]) == 0.0
    o = compare.parse_override("gains.L=diag:0.5")  # the older name of the law's gain
    assert o[1] == "controller.L"
    np.testing.assert_array_equal(o[2], 0.5 * np.eye(7))
    base, done = compare.base_scenario("ideal", [compare.parse_override("controller.K=diag:200")],
                                       duration=1.0)
    np.testing.assert_array_equal(base.controller.K, 200.0 * np.eye(2))
    assert done == ("controller.K=diag:200",)
    assert compare.parse_speeds("2,0.5") == (0.5, 2.0)
    with pytest.raises(studies.StudyError, match="set by --control-updates"):
        compare.parse_override("control_update=euler")
    plan = _plan(control_updates=("rk4", "euler"))
    assert list(plan) == ["ideal-adaptive-family", "ideal-ibvs", "realistic-adaptive-family",
                          "realistic-ibvs", "realistic-euler-adaptive-family",
                          "realistic-euler-ibvs"]
    a, b = plan["realistic-adaptive-family"], plan["realistic-euler-adaptive-family"]
    assert (a.base.control_update, b.base.control_update) == ("rk4", "euler")
    assert b.setting == "realistic-euler" and plan["ideal-ibvs"].base.control_update == "rk4"
    da = jaxvs.sim.scenario.scenario_to_dict(a.base)
    db = jaxvs.sim.scenario.scenario_to_dict(b.base)
    assert {k for k in da if da[k] != db[k]} == {"control_update"}
    ba, bb = a.build(np.arange(a.n_runs)), b.build(np.arange(b.n_runs))
    for f in compare.PLANT_FIELDS:  # common random numbers across the forms
        np.testing.assert_array_equal(studies.axes.get_field(ba, f), studies.axes.get_field(bb, f))
    # the default keeps the study names and configs of the single form
    assert a.config() == _plan()["realistic-adaptive-family"].config()


@pytest.mark.slow
def test_the_realistic_setting_under_two_update_forms(tmp_path):
    out = tmp_path / "forms"
    assert run_script("compare_controllers", [
        "--runs", "1", "--speeds", "1", "--duration", "0.2", "--no-progress", "--no-plots",
        "--host-devices", "1", "--settings", "realistic", "--controllers", "adaptive",
        "--check-step", "0", "--control-updates", "rk4,rk4_held", "--out", out]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s["controllers"]["adaptive"]) == {"description", "realistic", "realistic-rk4_held"}
    assert s["config"]["control_updates"] == ["rk4", "rk4_held"]
    assert set(s["studies"]) == {"realistic-adaptive-family",
                                 "realistic-rk4_held-adaptive-family"}
    rows = _rows(out)
    assert [r["setting"] for r in rows] == ["realistic", "realistic-rk4_held"]
    assert rows[0]["plant.m1"] == rows[1]["plant.m1"] and rows[0]["ise"] != rows[1]["ise"]
