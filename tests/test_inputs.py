"""Inputs whose results would not stay true (issue 29, items 4, 5 and 7): a latency longer
than the run and a latency buffer past what compiles, leaves a scenario never reads (grid
axes, sampled fields, tuned gains that change nothing), an update form without a digital
controller, options that were ignored or unbounded, and inputs that ended in a raw
traceback. Each is refused before anything compiles, naming the field or option and its
valid range. The scripts run in-process as a user runs them (tests/helpers.py), with the
tripwire of tests/test_scripts.py; every case of :data:`CASES` is a row of
docs/bad_inputs.md (``test_scripts.py::test_every_row_of_the_bad_input_tables_is_a_case``).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import bad_input_paths, run_script, set_tripwire

import jaxvs
from jaxvs import studies, tuning
from jaxvs.errors import UncertaintyError
from jaxvs.model import baselines
from jaxvs.model.planar.params import PlanarArm, planar_arm, validate_arm
from jaxvs.sim.batch import broadcast
from jaxvs.sim.validation import (MAX_FRAME_BUFFER, MAX_STEPS, check_read, traced_validity,
                                  unread_fields, validate_static)
from jaxvs.studies import camera
from jaxvs.studies.axes import parse_range, read_gains
from jaxvs.studies.uncertainty import Normal, UncertaintyModel, Uniform
from jaxvs.tuning.training import tune as _tune  # the tripwire replaces the module's name


@pytest.fixture(autouse=True)
def _restore(monkeypatch):
    """start() sets XLA_FLAGS and the warning format; undo both after each test."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)


@pytest.fixture
def tripwire(monkeypatch):
    """Any simulation fails the test."""
    set_tripwire(monkeypatch)


MC = ["--host-devices", "1", "--out", "OUT"]
OUT = ["--out", "OUT"]
HUGE = "99999999999999999999"
RUNS = ("must be an integer in [1, 100000000] (runs of one study: their metrics are kept in "
        "memory, 72 bytes a run), got '99999999999999999999'")
CHUNK = "must be an integer in [1, 1048576] (runs simulated at once), got '99999999999999999999'"
DT = ("argument --duration/--dt: dt=1e-300 s is not a normal float32 number, the scenario's "
      "dtype (from 1.175e-38 to 3.403e+38): the run would step by 0 or inf")
DURATION = ("argument --duration/--dt: duration / dt = 1e+30 / 0.001 = 1e+33 steps; a run takes "
            "at most 2147483647 steps (2**31 - 1: the loop's step index is an int32): give a "
            "shorter duration or a larger dt")
GAINS = "error: --gains GAINS: K must be a number or an array of numbers, got "

# (id, script, argv, exact last line of stderr); GAINS is a file holding GAIN_FILES[id].
CASES = [
    # item 4: a latency longer than the run, a latency buffer beyond what compiles
    ("camera latency longer than the run", "camera_study",
     MC + ["--grid", "product", "--frame-rates", "50", "--latencies", "10000", "--runs", "2",
           "--duration", "0.5"],
     "error: --latencies: a latency of 10000 ms is not shorter than the run (--duration 0.5 s): "
     "a frame arrives a latency after it is taken, so the controller would see only the frame "
     "of t = 0; give latencies in [0, 500) ms"),
    ("camera latency of the run's length", "camera_study",
     MC + ["--latencies", "0,500", "--duration", "0.5"],
     "error: --latencies: a latency of 500 ms is not shorter than the run (--duration 0.5 s): a "
     "frame arrives a latency after it is taken, so the controller would see only the frame of "
     "t = 0; give latencies in [0, 500) ms"),
    ("camera latency buffer too large", "camera_study",
     MC + ["--grid", "product", "--frame-rates", "1000", "--latencies", "100", "--duration",
           "0.5"],
     "error: --latencies: a latency of 100 ms at 1000 Hz needs a latency buffer of "
     "ceil(latency x frame rate) + 1 = 101 frames, more than the 64 a scenario may hold "
     "(Scenario.frame_buffer: the buffer is unrolled in the compiled program, which grows with "
     "it); lower the latencies or the frame rates"),
    # item 5: options that were ignored or unbounded, axes on leaves never read
    ("tune docs empty", "tune_gains", OUT + ["--docs", ""],
     "error: --docs '': an empty path; give the folder for the results (an empty path would "
     "write them into the current directory)"),
    ("tune lr 1e308", "tune_gains", OUT + ["--lr", "1e308"],
     "tune_gains.py: error: argument --lr: must be a number <= 10, got '1e308'"),
    ("tune_realistic lr 1e308", "tune_realistic", OUT + ["--lr", "1e308"],
     "tune_realistic.py: error: argument --lr: must be a number <= 10, got '1e308'"),
    ("grid axis on a circle's normal", "gain_grid", MC + ["--axis", "obstacle.normal[0]=0,1"],
     "gain_grid.py: error: argument --axis: unknown field name 'obstacle.normal[0]': give a "
     'gain (Lambda, K, Gamma, L, Mm, Bb, Kk, b0, b1; matrices and vectors also as e.g. '
     "'K[0]', 'Kk[1]'), a leaf of the control law AdaptiveLaw (controller.Lambda, "
     'controller.K, controller.Gamma, controller.L, controller.theta_hat0) or another array '
     "leaf of the scenario by its dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', "
     "'actuator.tau_max[0]', 'plant.m1'); obstacle.normal is a leaf of a wall obstacle "
     "(jaxvs.Wall), read only by one: this scenario's obstacle is a circle (jaxvs.Obstacle), "
     'whose leaves are obstacle.center, obstacle.radius, obstacle.r, obstacle.stiffness'),
    ("grid axis on a circle path's direction", "gain_grid",
     MC + ["--axis", "path.direction[1]=0,1"],
     "gain_grid.py: error: argument --axis: unknown field name 'path.direction[1]': give a "
     'gain (Lambda, K, Gamma, L, Mm, Bb, Kk, b0, b1; matrices and vectors also as e.g. '
     "'K[0]', 'Kk[1]'), a leaf of the control law AdaptiveLaw (controller.Lambda, "
     'controller.K, controller.Gamma, controller.L, controller.theta_hat0) or another array '
     "leaf of the scenario by its dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', "
     "'actuator.tau_max[0]', 'plant.m1'); path.direction is a leaf of a line path "
     "(jaxvs.LinePath), read only by one: this scenario's path is a circle "
     '(jaxvs.CirclePath), whose leaves are path.center, path.radius, path.omega, path.phase'),
    ("grid axis on the latency of the continuous loop", "gain_grid",
     MC + ["--axis", "sensor.latency=0,0.02"],
     "error: --axis: grid axis 'sensor.latency': sensor.latency is read only by a digital "
     "controller (control_period > 0, docs/model.md §11); this scenario runs the continuous "
     "loop, so its values change nothing"),
    # item 7: raw tracebacks and unbounded integers
    ("grid log range with a negative end", "gain_grid", MC + ["--axis", "K=log:-1:10:3"],
     "gain_grid.py: error: argument --axis: log range needs positive ends a, b (log:a:b:n, a "
     "geometric range), got 'log:-1:10:3'"),
    ("grid mc-runs huge", "gain_grid", MC + ["--mc-runs", HUGE],
     "gain_grid.py: error: argument --mc-runs: " + RUNS.replace("[1,", "[0,")),
    ("mc runs huge", "monte_carlo", MC + ["--runs", HUGE],
     f"monte_carlo.py: error: argument --runs: {RUNS}"),
    ("mc chunk huge", "monte_carlo", MC + ["--chunk", HUGE],
     f"monte_carlo.py: error: argument --chunk: {CHUNK}"),
    ("mc dt 1e-300", "monte_carlo", MC + ["--dt", "1e-300"], f"monte_carlo.py: error: {DT}"),
    ("mc duration 1e30", "monte_carlo", MC + ["--duration", "1e30"],
     f"monte_carlo.py: error: {DURATION}"),
    ("camera runs huge", "camera_study", MC + ["--runs", HUGE],
     f"camera_study.py: error: argument --runs: {RUNS}"),
    ("camera chunk huge", "camera_study", MC + ["--chunk", HUGE],
     f"camera_study.py: error: argument --chunk: {CHUNK}"),
    ("camera dt 1e-300", "camera_study", MC + ["--dt", "1e-300"],
     f"camera_study.py: error: {DT}"),
    ("camera duration 1e30", "camera_study", MC + ["--duration", "1e30"],
     f"camera_study.py: error: {DURATION}"),
    ("camera points x runs", "camera_study", MC + ["--runs", "20000000"],
     "error: --runs 20000000: 9 grid points x 20000000 runs = 180000000 runs, more than the "
     "100000000 of one study; give --runs <= 11111111"),
    ("camera gains not a number", "camera_study", MC + ["--gains", "GAINS"], GAINS + "'abc'"),
    ("camera gains ragged", "camera_study", MC + ["--gains", "GAINS"], GAINS + "[[1, 2], [3]]"),
    ("camera gains nested object", "camera_study", MC + ["--gains", "GAINS"],
     GAINS + "{'a': 1}"),
    ("compare runs huge", "compare_controllers", MC + ["--runs", HUGE],
     f"compare_controllers.py: error: argument --runs: {RUNS}"),
    ("tune batch huge", "tune_gains", OUT + ["--batch", HUGE],
     f"tune_gains.py: error: argument --batch: {CHUNK}"),
    ("sensitivity runs 2**40", "sensitivity", MC + ["--runs", str(2**40)],
     "sensitivity.py: error: argument --runs: must be an integer in [2, 67108864] (a power of "
     "two; the Sobol' study runs --runs x (d + 2) closed loops), got '1099511627776'"),
    ("sensitivity runs x quantities", "sensitivity",
     MC + ["--runs", str(2**22), "--preset", "paper"],
     "error: --runs 4194304: n = 4194304 Sobol' base samples of d = 24 quantities run n x d = "
     "100663296 closed loops in one call, more than the 100000000 runs of one study: give n "
     "<= 2097152"),
    ("sensitivity jac-chunk huge", "sensitivity", MC + ["--jac-chunk", HUGE],
     f"sensitivity.py: error: argument --jac-chunk: {CHUNK}"),
]
GAIN_FILES = {"camera gains not a number": {"K": "abc"},
              "camera gains ragged": {"K": [[1, 2], [3]]},
              "camera gains nested object": {"K": {"a": 1}}}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_before_simulating(case, tmp_path, capsys, tripwire):
    name, script, argv, message = case
    paths = bad_input_paths(tmp_path)
    if name in GAIN_FILES:
        paths["GAINS"] = str(tmp_path / "gains.json")
        Path(paths["GAINS"]).write_text(json.dumps(GAIN_FILES[name]))

    def sub(text):
        for k, v in paths.items():
            text = text.replace(k, v or k)
        return text

    code = run_script(script, [sub(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err and err[-1] == sub(message)
    out = Path(paths["OUT"])
    assert not (out / "chunks").exists() and not (out / "summary.json").exists()


def test_the_help_states_the_latency_bounds():
    from helpers import script_namespace

    text = " ".join(script_namespace("camera_study")["build_parser"]().format_help().split())
    assert ("camera latencies, ms, each shorter than --duration (a frame arrives a latency "
            "after it is taken); a point's latency buffer, ceil(latency x frame rate) + 1 "
            f"frames, holds at most {MAX_FRAME_BUFFER}") in text


# --- the library: one scenario structure per preset, built once ---------------------------------

@pytest.fixture(scope="module")
def sc():
    return {"paper": jaxvs.paper_scenario(duration=0.1),
            "wall": jaxvs.wall_scenario(duration=0.1),
            "realistic": jaxvs.realistic_scenario(duration=0.1),
            "three_link": jaxvs.three_link_scenario(duration=0.1)}


@pytest.mark.slow
def test_a_latency_not_shorter_than_the_run_is_refused(sc):
    r = sc["realistic"]
    jaxvs.validate(r.replace(sensor=r.sensor.replace(latency=0.06), frame_buffer=4))
    for lat in (0.1, 0.5):
        bad = r.replace(sensor=r.sensor.replace(latency=lat), frame_buffer=64)
        with pytest.raises(jaxvs.ScenarioError, match=r"^sensor.latency must be shorter than "
                                                      r"the run \(duration=0.1 s\): .* give a "
                                                      r"latency in \[0, 0.1\) s$"):
            jaxvs.validate(bad)
        assert not bool(traced_validity(bad))  # flagged INVALID_INPUT under jit as well
    assert bool(traced_validity(r))


def test_the_frame_buffer_is_bounded(sc):
    r = sc["realistic"]
    assert validate_static(r.replace(frame_buffer=MAX_FRAME_BUFFER)).frame_buffer == 64
    with pytest.raises(jaxvs.ScenarioError, match=r"^frame_buffer=65 frames: at most 64 \(the "
                                                  r"buffer is unrolled"):
        validate_static(r.replace(frame_buffer=65))
    with pytest.raises(studies.StudyError, match="needs a latency buffer of .* = 65 frames, "
                                                 "more than the 64"):
        camera.check_latencies([1000.0], [64.0], 1.0, "product")
    camera.check_latencies([1000.0], [63.0], 1.0, "product")  # 64 frames: accepted
    with pytest.raises(studies.StudyError, match=r"a latency of 1000 ms is not shorter than "
                                                 r"the run \(--duration 1 s\)"):
        camera.check_latencies([50.0], [0.0, 1000.0], 1.0)


def test_steps_and_time_steps_are_bounded():
    with pytest.raises(jaxvs.ScenarioError, match=r"^duration / dt = 1e\+30 / 0.001 = 1e\+33 "
                                                  r"steps; a run takes at most 2147483647 "):
        jaxvs.paper_scenario(duration=1e30)
    with pytest.raises(jaxvs.ScenarioError, match=r"^dt=1e-300 s is not a normal float32 "
                                                  r"number"):
        jaxvs.paper_scenario(dt=1e-300, duration=1e-297)
    with pytest.raises(jaxvs.ScenarioError, match=r"^duration / dt = .* steps; a run takes at "
                                                  r"most 2147483647"):
        validate_static(jaxvs.Scenario(dt=1e-300, duration=20.0, dtype="float64"))
    assert MAX_STEPS == 2**31 - 1
    validate_static(jaxvs.Scenario(dt=1e-3, duration=(2**31 - 1) * 1e-3))  # the bound itself
    with pytest.raises(jaxvs.ScenarioError, match=r"= 2\.147e\+09 steps; a run takes at most"):
        validate_static(jaxvs.Scenario(dt=1e-3, duration=2**31 * 1e-3))


def test_an_update_form_needs_a_digital_controller(sc):
    with pytest.raises(jaxvs.ScenarioError, match=r"^control_update='euler' needs a digital "
                                                  r"controller \(control_period > 0"):
        jaxvs.paper_scenario(control_update="euler")
    with pytest.raises(jaxvs.ScenarioError, match=r"^control_update='rk4_held' needs a digital"):
        jaxvs.validate(sc["paper"].replace(control_update="rk4_held"))
    assert jaxvs.realistic_scenario(duration=0.1, control_update="euler").control_update == \
        "euler"


@pytest.mark.parametrize("preset", ["paper_scenario", "three_link_scenario", "contour_scenario",
                                    "wall_scenario", "realistic_scenario"])
def test_a_preset_names_an_unknown_field(preset):
    with pytest.raises(jaxvs.ScenarioError, match=rf"^{preset}: 'foo' is not a field of "
                                                  rf"jaxvs.Scenario; its fields are plant, "
                                                  rf"camera, .*, frame_buffer, hardware "):
        getattr(jaxvs, preset)(foo=1)
    with pytest.raises(jaxvs.ScenarioError, match=rf"^{preset}: 'foo', 'bar' are not fields"):
        getattr(jaxvs, preset)(foo=1, bar=2)


def test_an_arm_of_strings_or_ragged_lists_is_named():
    with pytest.raises(jaxvs.ScenarioError, match=r"^plant.l must be real numbers \(m\), got "
                                                  r"tuple \('a', 'b', 'c'\)$"):
        jaxvs.three_link_scenario(plant=PlanarArm(l=("a", "b", "c")))
    with pytest.raises(jaxvs.ScenarioError, match=r"^plant.gravity must be real numbers"):
        validate_arm(PlanarArm(gravity="x"))
    with pytest.raises(jaxvs.ScenarioError, match=r"^plant.l must be real numbers"):
        planar_arm(("a", "b"), (1.0, 1.0), (0.2, 0.2), (0.1, 0.1))
    with pytest.raises(jaxvs.ScenarioError, match=r"^plant.l must be an array of real numbers "
                                                  r"\(one per link\), got a ragged sequence"):
        planar_arm([[1.0, 2.0], [3.0]], (1.0, 1.0), (0.2, 0.2), (0.1, 0.1))
    assert planar_arm((0.5, 0.5), (1, 1), (0.2, 0.2), (0.1, 0.1)).l.dtype == np.float64


def test_unread_fields_follow_the_static_structure(sc):
    p, w, r, t = sc["paper"], sc["wall"], sc["realistic"], sc["three_link"]
    u = unread_fields(p)
    assert {"sensor.frame_rate", "sensor.latency", "plant.payload_time", "sensor.quantize",
            "actuator.tau_max"} <= set(u)
    assert not {"obstacle.radius", "xi_d", "controller.Gamma", "gains.Kk"} & set(u)
    ur = unread_fields(r)  # the digital controller on real hardware
    assert not {"sensor.frame_rate", "sensor.latency", "plant.payload_time",
                "sensor.quantize"} & set(ur)
    assert "xi_d" in unread_fields(t) and "xi_d" not in u  # a pattern's desired images
    off = unread_fields(p.replace(force_mode="off"))
    assert {"obstacle.stiffness", "gains.Mm", "gains.Bb", "gains.Kk"} <= set(off)
    assert "obstacle.r" not in off  # the zone penalty reads it
    with pytest.raises(jaxvs.ScenarioError, match=r"^tuned gain 'Kk\[1\]': gains.Kk is not read "
                                                  r"with force_mode='off'"):
        check_read(p.replace(force_mode="off"), ["Kk[1]"], "tuned gain")
    check_read(p, ["Kk[1]", "q0[0]", "plant.m1", "transient"], "x")  # read: no error
    # The kinds carry only the leaves they read: a circle obstacle has no normal, a circle
    # path no direction, a wall no radius, the IBVS law no Gamma or L.
    names = lambda sc: set(jaxvs.sim.fields.shapes(sc))  # noqa: E731
    assert not {"obstacle.normal", "path.direction"} & names(p)
    assert {"obstacle.normal", "path.direction"} <= names(w) and "obstacle.radius" not in names(w)
    assert not {"controller.Gamma", "controller.L"} & names(baselines.ibvs(p))


def test_grid_axes_on_unread_fields_are_refused(sc):
    p, w, r = sc["paper"], sc["wall"], sc["realistic"]
    with pytest.raises(studies.StudyError, match=r"^unknown field name 'obstacle.normal\[0\]'.*"
                                                 r"; obstacle.normal is a leaf of a wall "
                                                 r"obstacle \(jaxvs.Wall\), read only by one: "
                                                 r"this scenario's obstacle is a circle"):
        studies.GainGrid(p, {"obstacle.normal[0]": [0.0, 1.0]})
    with pytest.raises(studies.StudyError, match=r"^unknown field name 'path.direction\[1\]'.*"
                                                 r"; path.direction is a leaf of a line path "
                                                 r"\(jaxvs.LinePath\), read only by one"):
        studies.grid_points({"path.direction[1]": [0.0, 1.0]}, base=p)
    with pytest.raises(studies.StudyError, match=r"^grid axis 'plant.payload_time': "
                                                 r"plant.payload_time is read only with "
                                                 r"Scenario.hardware=True"):
        studies.GainGrid(p, {"plant.payload_time": [1.0, 2.0]})
    with pytest.raises(studies.StudyError, match=r"^unknown field name 'Gamma'.*the control law "
                                                 r"IBVS"):
        studies.GainGrid(baselines.ibvs(p), {"Gamma": [0.5, 1.0]})
    # read under the conditions that hold there: accepted
    studies.GainGrid(w, {"obstacle.normal[0]": [0.1, 0.2], "path.direction[1]": [0.1, 0.2]})
    studies.GainGrid(r, {"sensor.latency": [0.0, 0.02], "plant.payload_time": [0.01, 0.05]})


def test_sampled_fields_the_scenario_does_not_read_are_refused(sc, tripwire):
    p, w = sc["paper"], sc["wall"]
    model = UncertaintyModel({"plant.m1": Uniform(10), "obstacle.normal": Normal(0.1)})
    with pytest.raises(UncertaintyError, match=r"obstacle.normal is a leaf of a wall obstacle"):
        model.check_shapes(p)
    model.check_shapes(w)
    with pytest.raises(UncertaintyError, match=r"path.direction is a leaf of a line path"):
        studies.monte_carlo(p, UncertaintyModel({"path.direction[1]": Uniform(10)}), 8,
                            progress=False)
    with pytest.raises(UncertaintyError, match=r"^uncertainty model field 'plant.payload_time'"):
        studies.gain_grid(p, {"K": [50.0, 100.0]}, mc_runs=2, progress=False,
                          model=UncertaintyModel({"plant.payload_time": Uniform(10)}))
    from jaxvs.analysis import sensitivity as sens

    with pytest.raises(UncertaintyError, match=r"obstacle.normal is a leaf of a wall obstacle"):
        sens.sobol_study(p, model, 8, progress=False)
    with pytest.raises(studies.StudyError, match=r"^n = 2097152 Sobol' base samples of d = 49 "
                                                 r"quantities run n x d = 102760448 closed loops "
                                                 r"in one call, more than the 100000000 runs of "
                                                 r"one study: give n <= 1048576$"):
        sens.sobol_study(p, UncertaintyModel({"gains.Gamma": Uniform(1)}), 2**21,
                         progress=False)


def test_tuned_gains_the_scenario_does_not_read_are_refused(sc, tripwire):
    ib = baselines.ibvs(sc["paper"])
    with pytest.raises(tuning.TuningError, match=r"Gamma.*IBVS"):
        tuning.parametrize("K,Gamma", ib)
    batch = broadcast(ib, 2)  # tune() builds the parametrisation from its first scenario
    with pytest.raises(tuning.TuningError, match=r"L.*IBVS"):
        _tune(batch, "K,L", tuning.Objective(horizon=0.1), iters=1, progress=False)
    tuning.parametrize("Gamma,Kk", sc["paper"])
    off = sc["paper"].replace(force_mode="off")
    with pytest.raises(tuning.TuningError, match=r"^tuned gain 'Kk': gains.Kk is not read with "
                                                 r"force_mode='off'"):
        tuning.parametrize("K,Kk", off)


def test_raw_tracebacks_are_named_errors(sc, tmp_path, tripwire):
    p = sc["paper"]
    with pytest.raises(studies.StudyError, match=r"^grid axis 'K' must be real numbers \(a "
                                                 r"sequence or array\), got str '1,2'; a range "
                                                 r"text goes through .*parse_range"):
        studies.gain_grid(p, {"K": "1,2"}, progress=False)
    with pytest.raises(studies.StudyError, match=r"^grid axis 'K' must be real numbers"):
        studies.GainGrid(p, {"K": [{"a": 1}]})
    with pytest.raises(studies.StudyError, match=r"^out_dir 'a\\x00b': a path cannot hold a NUL "
                                                 r"character"):
        studies.monte_carlo(p, studies.default_model(), 8, out_dir="a\0b", progress=False)
    with pytest.raises(studies.StudyError, match=r"^log range needs positive ends a, b"):
        parse_range("log:-1:10:3")
    with pytest.raises(studies.StudyError, match=r"^range ends must be finite numbers"):
        parse_range("log:1:inf:3")
    with pytest.raises(studies.StudyError, match=r"^range '1:2:99999999999' has n = "
                                                 r"99999999999 values: at most 100000000"):
        parse_range("1:2:99999999999")
    with pytest.raises(studies.StudyError, match=r"^n_runs must be at most 100000000"):
        studies.monte_carlo(p, studies.default_model(), 10**20, progress=False)
    with pytest.raises(studies.StudyError, match=r"^chunk \(runs per chunk\) must be at most "
                                                 r"1048576, got 100000000000000000000"):
        studies.monte_carlo(p, studies.default_model(), 8, chunk=10**20, progress=False)
    with pytest.raises(studies.StudyError, match=r"^the grid has 10000 x 10000 x 2 = 200000000 "
                                                 r"points: at most 100000000"):
        studies.grid_points({"K": np.ones(10000), "Lambda": np.ones(10000), "b0": [1.0, 2.0]})
    with pytest.raises(studies.StudyError, match=r"^the grid's 2 points x mc_runs=60000000 = "
                                                 r"120000000 runs: at most 100000000"):
        studies.GainGrid(p, {"K": [50.0, 100.0]}, model=studies.plant_model(), mc_runs=6 * 10**7)
    good = tmp_path / "g.json"
    good.write_text(json.dumps({"K": [120.0, 80.0], "Lambda": 20}))
    g = read_gains(good, p)
    assert np.allclose(np.diag(g.controller.K), [120, 80])
    assert np.allclose(np.diag(g.controller.Lambda), 20)
    for bad in ({"K": "abc"}, {"K": True}, {"K": None}, {"K": [1, "2"]}, {"K": [[1, 2], [3]]},
                {"K": {"a": 1}}):
        good.write_text(json.dumps(bad))
        with pytest.raises(studies.StudyError, match=r"^--gains .*: K must be a number or an "
                                                     r"array of numbers, got "):
            read_gains(good, p)
