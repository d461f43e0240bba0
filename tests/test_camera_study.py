"""Grids over camera timing and other scenario fields, the camera study's library
(jaxvs.studies.camera) and sweeps/camera_study.py."""

import json

import numpy as np
import pytest
from helpers import run_script

import jaxvs
from jaxvs import studies
from jaxvs.sim import rollout
from jaxvs.studies import camera
from jaxvs.studies.axes import axis_targets, parse_axis_name


def _base():
    return jaxvs.realistic_scenario(duration=0.2)


def test_axis_names():
    assert parse_axis_name("K") == ("controller.K", None)  # the law's gains (jaxvs.sim.fields)
    assert parse_axis_name("Lambda[1]") == ("controller.Lambda", 1)
    assert parse_axis_name("b0") == ("gains.b0", None)
    assert parse_axis_name("sensor.frame_rate") == ("sensor.frame_rate", None)
    assert parse_axis_name("actuator.tau_max[0]") == ("actuator.tau_max", 0)
    assert axis_targets("actuator.tau_max") == [("actuator.tau_max", 0),
                                                ("actuator.tau_max", 1)]
    with pytest.raises(studies.StudyError, match="unknown field name 'sensor.fps'"):
        parse_axis_name("sensor.fps")
    with pytest.raises(studies.StudyError, match="scalar and takes no index"):
        parse_axis_name("sensor.latency[0]")
    with pytest.raises(studies.StudyError, match="same entry"):
        studies.grid_points({"actuator.tau_max": [1.0], "actuator.tau_max[1]": [2.0]})


@pytest.mark.slow
def test_grid_axes_on_sensor_fields_build_the_intended_scenarios():
    traces = rollout.TRACE_COUNT[0]
    base = _base()
    grid = studies.GainGrid(base, {"sensor.frame_rate": [100.0, 50.0],
                                   "sensor.latency": [0.0, 0.02],
                                   "actuator.tau_max[0]": [200.0], "K": [80.0]})
    assert grid.n_points == 4
    b = grid.build(np.arange(4))
    np.testing.assert_array_equal(b.sensor.frame_rate, [100.0, 100.0, 50.0, 50.0])
    np.testing.assert_array_equal(b.sensor.latency, [0.0, 0.02, 0.0, 0.02])
    np.testing.assert_array_equal(b.actuator.tau_max, [[200.0, 100.0]] * 4)
    np.testing.assert_array_equal(b.controller.K, [80.0 * np.eye(2)] * 4)
    # Fields not on an axis keep the base's values.
    np.testing.assert_array_equal(b.sensor.pixel_noise, [0.5] * 4)
    np.testing.assert_array_equal(b.plant.friction_viscous, [[0.5, 0.2]] * 4)
    one = grid.point_scenario(3)
    assert float(one.sensor.frame_rate) == 50.0 and float(one.sensor.latency) == 0.02

    # zip: the axes are the points; with a Monte Carlo sample, the same plants at every point.
    model = studies.default_model()
    mc = studies.GainGrid(base, {"sensor.frame_rate": [1000.0, 25.0],
                                 "sensor.latency": [0.0, 0.04]}, mode="zip", model=model,
                          mc_runs=3, seed=7)
    b = mc.build(np.arange(6))
    np.testing.assert_array_equal(b.sensor.frame_rate, [1000.0] * 3 + [25.0] * 3)
    np.testing.assert_array_equal(b.sensor.latency, [0.0] * 3 + [0.04] * 3)
    np.testing.assert_array_equal(b.plant.m1[:3], b.plant.m1[3:])
    assert np.unique(b.plant.m1[:3]).size == 3
    with pytest.raises(studies.StudyError, match="which the uncertainty model samples"):
        studies.GainGrid(base, {"plant.m1": [20.0]}, model=model, mc_runs=2)
    with pytest.raises(studies.StudyError, match="equal length"):
        studies.GainGrid(base, {"sensor.frame_rate": [50.0, 25.0], "sensor.latency": [0.0]},
                         mode="zip")
    assert rollout.TRACE_COUNT[0] == traces


def test_invalid_frame_rate_points_are_rejected_before_compiling(tmp_path):
    traces = rollout.TRACE_COUNT[0]
    base = _base()
    # 1/30 s = 33.33 ms is not a whole number of 1 ms ticks: the point is named.
    with pytest.raises(jaxvs.ScenarioError,
                       match=r"grid point 2 \{'sensor.frame_rate': 30.0\}: 1 / sensor.frame_rate "
                             r"must be a whole multiple of control_period"):
        studies.gain_grid(base, {"sensor.frame_rate": [100.0, 50.0, 30.0]}, progress=False)
    with pytest.raises(jaxvs.ScenarioError, match=r"grid point 1 .*sensor.latency must be a "
                                                  r"whole multiple"):
        studies.gain_grid(base, {"sensor.latency": [0.02, 0.0125]}, progress=False)
    with pytest.raises(jaxvs.ScenarioError, match=r"grid point 1 .*raise Scenario.frame_buffer"):
        studies.gain_grid(base, {"sensor.frame_rate": [50.0, 1000.0]}, progress=False)
    # Frame timing needs the digital controller: the continuous loop does not read it.
    with pytest.raises(jaxvs.StudyError, match="sensor.frame_rate is read only by a digital "
                                               "controller"):
        studies.gain_grid(jaxvs.paper_scenario(duration=0.2), {"sensor.frame_rate": [50.0]},
                          progress=False)
    # The script refuses 30 Hz with a hint, before building anything.
    assert run_script("camera_study", ["--out", tmp_path / "bad", "--frame-rates", "50,30"]) == 2
    assert rollout.TRACE_COUNT[0] == traces


@pytest.mark.slow
def test_camera_study_main_writes_a_row_per_frame_rate_and_latency(tmp_path):
    out = tmp_path / "cam"
    rc = run_script("camera_study", ["--out", out, "--runs", "2", "--duration", "0.2",
                                     "--frame-rates", "100,50", "--latencies", "0,20",
                                     "--check-step", "0", "--no-progress", "--chunk", "8",
                                     "--host-devices", "1"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    got = sorted((r["frame_rate_hz"], r["latency_ms"]) for r in s["rows"])
    # cross: the frame rates at zero latency, the latencies at --latency-rate (50 Hz)
    assert got == [(50.0, 0.0), (50.0, 20.0), (100.0, 0.0)]
    for r in s["rows"]:
        assert r["n_runs"] == 2 and 0.0 <= r["failure_rate"] <= 1.0
        assert set(r["failure_classes"]) == set(studies.FAILURE_CLASSES)
        assert r["nominal"]["status"] == "ok"
        assert r["median_ise"] is None or r["median_ise"] > 0
    assert s["hardware"] == "realistic" and s["frame_buffer"] == 2
    lines = (out / "camera_study.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + 3 and lines[0].startswith("point,frame_rate_hz")
    assert (out / "camera_study.png").stat().st_size > 0
    assert len((out / "runs.csv").read_text().strip().splitlines()) == 1 + 3 * 2


def test_camera_points_are_the_cross_or_the_product_without_duplicates():
    f, lat = camera.camera_points([1000.0, 200.0, 50.0], [0.0, 10.0, 20.0], "cross", 50.0)
    # the frame rates at zero latency, then the latencies at 50 Hz; (50 Hz, 0) only once
    np.testing.assert_array_equal(f, [1000.0, 200.0, 50.0, 50.0, 50.0])
    np.testing.assert_array_equal(lat, [0.0, 0.0, 0.0, 0.01, 0.02])
    f, lat = camera.camera_points([100.0, 50.0, 50.0], [0.0, 20.0], "product")
    np.testing.assert_array_equal(f, [100.0, 100.0, 50.0, 50.0])
    np.testing.assert_array_equal(lat, [0.0, 0.02, 0.0, 0.02])
    # the one grid_points of jaxvs.studies: one axis at a time around a centre
    pts = studies.grid_points({"K": [1.0, 2.0], "Lambda": [3.0]}, "one_at_a_time",
                              center={"Lambda": 15.0})
    np.testing.assert_array_equal(pts["K"], [1.0, 2.0, np.nan])
    np.testing.assert_array_equal(pts["Lambda"], [15.0, 15.0, 3.0])
    assert camera.frames_in_flight([100.0, 50.0], [0.0, 0.02]) == 2
    assert camera.frames_in_flight([1000.0], [0.04]) == 41
    # the realistic hardware's own 50 Hz, 20 ms (the base, validated before the points)
    assert camera.frame_buffer([50.0], [0.0]) == 2 and camera.frame_buffer([50.0], [0.0],
                                                                           "ideal") == 1
    assert camera.frame_buffer([1000.0], [0.04]) == 41
    with pytest.raises(studies.StudyError, match="'cross' or 'product'"):
        camera.camera_points([50.0], [0.0], "zip")


def test_camera_timing_checks_name_the_bad_value():
    assert camera.period_problem(1e-3, 1e-3, 1.0) is None
    assert "not a whole multiple of --dt" in camera.period_problem(1.5e-3, 1e-3, 1.0)
    assert "does not divide --duration" in camera.period_problem(3e-3, 1e-3, 1.0)
    camera.check_timing([1000.0, 50.0, 25.0], [0.0, 20.0], 1e-3)
    with pytest.raises(studies.StudyError, match=r"frame rate 30 Hz: .* use 30.303 Hz"):
        camera.check_timing([30.0], [0.0], 1e-3)
    with pytest.raises(studies.StudyError, match="latency 0.5 ms is not a whole number"):
        camera.check_timing([50.0], [0.5], 1e-3)
    with pytest.raises(studies.StudyError, match="--latencies must be >= 0 ms"):
        camera.check_timing([50.0], [-1.0], 1e-3)


def test_camera_base_is_the_realistic_preset_and_takes_gains_from_a_file(tmp_path):
    base = camera.base_scenario("realistic", duration=0.2, control_period=1e-3, frame_buffer=2)
    want = jaxvs.realistic_scenario(duration=0.2, control_period=1e-3, frame_buffer=2)
    assert jaxvs.sim.scenario.scenario_to_dict(base) == \
        jaxvs.sim.scenario.scenario_to_dict(want)
    ideal = camera.base_scenario("ideal", duration=0.2, control_update="euler")
    assert ideal.control_period == 1e-3 and not ideal.hardware
    assert ideal.control_update == "euler" and float(ideal.sensor.pixel_noise) == 0.0
    wall = camera.base_scenario("realistic", task=jaxvs.wall_scenario, duration=0.2)
    assert isinstance(wall.obstacle, jaxvs.Wall) and wall.hardware and wall.control_period == 1e-3
    f = tmp_path / "gains.json"
    f.write_text(json.dumps({"tuned": {"K": [50.0, 60.0], "b0": 2500.0}}))
    sc = camera.base_scenario("realistic", duration=0.2, gains_file=f)
    np.testing.assert_array_equal(sc.controller.K, np.diag([50.0, 60.0]))
    assert float(sc.gains.b0) == 2500.0 and float(sc.gains.b1) == float(jaxvs.Gains().b1)
    np.testing.assert_array_equal(sc.controller.Lambda, jaxvs.AdaptiveLaw().Lambda)
    # dotted names and full matrices too (the law's leaves, jaxvs.sim.fields)
    f.write_text(json.dumps({"controller.Lambda": [[10.0, 0.0], [0.0, 12.0]], "Kk": [20.0, 25.0]}))
    sc = camera.base_scenario("realistic", duration=0.2, gains_file=f)
    np.testing.assert_array_equal(sc.controller.Lambda, np.diag([10.0, 12.0]))
    np.testing.assert_array_equal(sc.gains.Kk, [20.0, 25.0])
    f.write_text(json.dumps({"Kp": 1.0}))
    with pytest.raises(studies.StudyError, match="--gains .*: unknown field name 'Kp'"):
        camera.base_scenario("realistic", duration=0.2, gains_file=f)
    f.write_text(json.dumps({"K": [1.0, 2.0, 3.0]}))
    with pytest.raises(studies.StudyError, match=r"--gains .*: K has shape \(3,\); give \(2, 2\) "
                                                 r"or its diagonal"):
        camera.base_scenario("realistic", duration=0.2, gains_file=f)


@pytest.mark.slow
def test_camera_study_runs_a_study_per_update_form_on_the_same_plants(tmp_path):
    """--control-updates rk4,euler: a study per form in OUT/FORM (rows, runs, summary, its
    config naming the form), the same plants in both, and OUT's summary, rows and figure
    side by side."""
    out = tmp_path / "cam"
    assert run_script("camera_study", [
        "--out", out, "--runs", "2", "--duration", "0.1", "--frame-rates", "50",
        "--latencies", "0", "--check-step", "0", "--no-progress", "--chunk", "8",
        "--host-devices", "1", "--control-updates", "rk4,euler"]) == 0
    top = json.loads((out / "summary.json").read_text())
    assert top["control_updates"] == ["rk4", "euler"] and set(top["forms"]) == {"rk4", "euler"}
    for form in ("rk4", "euler"):
        s = json.loads((out / form / "summary.json").read_text())
        assert s["control_update"] == form and s["config"]["base"]["control_update"] == form
        assert len(s["rows"]) == 1 and s["rows"][0]["n_runs"] == 2
        assert (out / form / "camera_study.png").stat().st_size > 0
    # The same sample (model, seed: keyed plants) and the same base but for the form.
    cfg = {f: json.loads((out / f / "study_config.json").read_text()) for f in ("rk4", "euler")}
    assert cfg["rk4"]["uncertainty"] == cfg["euler"]["uncertainty"]
    assert cfg["rk4"]["seed"] == cfg["euler"]["seed"]
    assert {k for k, v in cfg["rk4"]["base"].items()
            if cfg["euler"]["base"][k] != v} == {"control_update"}
    rows = (out / "camera_study.csv").read_text().splitlines()
    assert rows[0].startswith("control_update,point,frame_rate_hz") and len(rows) == 3
    assert {r.split(",")[0] for r in rows[1:]} == {"rk4", "euler"}
    assert (out / "camera_study_forms.png").stat().st_size > 0
    a, b = (json.loads((out / f / "summary.json").read_text())["rows"][0] for f in ("rk4", "euler"))
    assert a["median_ise"] != b["median_ise"]  # the forms are different programs
