"""Grids over camera timing and other scenario fields, and sweeps/camera_study.py."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

import jaxvs
from jaxvs import studies
from jaxvs.sim import rollout
from jaxvs.studies.axes import axis_targets, parse_axis_name

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("camera_study",
                                                  ROOT / "sweeps" / "camera_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _base():
    return jaxvs.realistic_scenario(duration=0.2)


def test_axis_names():
    assert parse_axis_name("K") == ("gains.K", None)
    assert parse_axis_name("Lambda[1]") == ("gains.Lambda", 1)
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
    np.testing.assert_array_equal(b.gains.K, [80.0 * np.eye(2)] * 4)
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
    # Frame timing needs the digital controller.
    with pytest.raises(jaxvs.ScenarioError, match="need a digital controller"):
        studies.gain_grid(jaxvs.paper_scenario(duration=0.2), {"sensor.frame_rate": [50.0]},
                          progress=False)
    # The script refuses 30 Hz with a hint, before building anything.
    with pytest.raises(SystemExit) as exc:
        _script().main(["--out", str(tmp_path / "bad"), "--frame-rates", "50,30"])
    assert exc.value.code == 2
    assert rollout.TRACE_COUNT[0] == traces


def test_camera_study_main_writes_a_row_per_frame_rate_and_latency(tmp_path):
    out = tmp_path / "cam"
    rc = _script().main(["--out", str(out), "--runs", "2", "--duration", "0.2",
                         "--frame-rates", "100,50", "--latencies", "0,20",
                         "--check-step", "0", "--no-progress", "--chunk", "8"])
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
