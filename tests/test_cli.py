"""The ``jaxvs paper`` command: figures and a metrics file; a diverged run still writes its
results and exits 1; bad input exits 2 before anything is simulated."""

import json
import os

import numpy as np
import pytest

import jaxvs.sim.rollout
from jaxvs import _io
from jaxvs.cli import main

FILES = {"fig2_path.png", "fig3_image_error.png", "fig4_parameters.png", "fig5_parameters.png",
         "torques.png", "metrics.json", "trajectory.npz"}


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail the test if the command gets as far as simulating."""
    def simulate(*args, **kwargs):
        raise AssertionError("simulate was called")

    monkeypatch.setattr(jaxvs.sim.rollout, "simulate", simulate)


@pytest.mark.slow
def test_paper_command_writes_figures_and_metrics(tmp_path, capsys):
    assert main(["paper", "--out", str(tmp_path), "--duration", "2", "--save-every", "20"]) == 0
    assert FILES <= {p.name for p in tmp_path.iterdir()}
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    info = json.loads((tmp_path / "metrics.json").read_text())
    m = info["metrics"]
    assert m["status"] == 0 and m["status_text"] == "ok" and m["t_fail"] is None
    # 2 s is not longer than the 2 s transient: no max |e| to report, and the CLI says so.
    assert m["max_err"] is None and m["final_err"] > 0
    assert info["config"]["duration"] == 2.0 and info["config"]["dtype"] == "float64"
    assert {"jax", "devices", "compile_s"} <= set(info["run_info"])
    out = capsys.readouterr().out
    assert "min clearance" in out
    assert "n/a (run not longer than the 2 s transient)" in out


@pytest.mark.slow
def test_diverged_run_writes_results_and_exits_1(tmp_path, capsys):
    # RK4 at 10 ms passes the filter-pole check but the loop blows up in the first step.
    assert main(["paper", "--out", str(tmp_path), "--dt", "0.01", "--duration", "2",
                 "--save-every", "1"]) == 1
    assert FILES <= {p.name for p in tmp_path.iterdir()}
    m = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    assert m["status"] == 2 and m["status_text"] == "joint speed above max_joint_speed"
    t_fail = m["t_fail"]
    assert 0.0 <= t_fail < 0.1
    assert m["max_err"] is None and m["final_err"] is None
    assert m["last_finite_sample_t"] == pytest.approx(t_fail)
    traj = np.load(tmp_path / "trajectory.npz")
    q = traj["q"]
    k = int(round(t_fail / 0.01))  # samples up to the failing step's start are finite
    assert q.shape == (201, 2)
    assert np.isfinite(q[:k + 1]).all() and np.isnan(q[k + 1:]).all()
    err = capsys.readouterr().err
    assert f"diverged at t = {t_fail:g} s" in err and "joint speed" in err


def test_save_every_below_1_is_rejected_before_simulating(tmp_path, capsys, no_simulation):
    out = tmp_path / "out"
    assert main(["paper", "--out", str(out), "--save-every", "0"]) == 2
    assert "jaxvs: error: --save-every must be an integer >= 1" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("args,message", [
    (["--dt", "0.02"], "dt=0.02 s is too large"),
    (["--duration", "0"], "--duration must be a positive finite number"),
    (["--duration", "nan"], "--duration must be a positive finite number"),
    (["--dt=-0.001"], "--dt must be a positive finite number"),
    (["--duration", "1.0005"], "whole number of steps"),
    (["--duration", "0.01", "--save-every", "11"], "--save-every must be at most"),
])
def test_bad_options_exit_2_before_simulating(tmp_path, capsys, no_simulation, args, message):
    out = tmp_path / "out"
    assert main(["paper", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxvs: error: ") and message in err
    assert not out.exists()


def test_bad_out_exits_2_before_simulating(tmp_path, capsys, no_simulation):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for out, message in ((a_file, "exists and is not a folder"),
                         (a_file / "sub", "cannot create the folder")):
        assert main(["paper", "--out", str(out), "--duration", "1"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"jaxvs: error: --out {out}: ") and message in err
    assert a_file.read_text() == "x"


def test_read_only_out_exits_2(tmp_path, capsys, no_simulation, monkeypatch):
    ro = tmp_path / "read_only"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # as root every folder is writable: fake the refusal
            def refuse(*args, **kwargs):
                raise PermissionError(13, "Permission denied")

            monkeypatch.setattr(_io.tempfile, "mkstemp", refuse)  # the check of --out
        assert main(["paper", "--out", str(ro), "--duration", "1"]) == 2
    finally:
        ro.chmod(0o755)
    err = capsys.readouterr().err
    assert f"--out {ro}: the folder is not writable" in err
    assert not any(ro.iterdir())


def test_help_cites_the_model_page(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["paper", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "docs/model.md" in out and "SPEC" not in out


@pytest.mark.slow
def test_paper_command_runs_the_pattern_and_contour_scenarios(tmp_path):
    for name in ("pattern", "contour", "wall"):
        out = tmp_path / name
        assert main(["paper", "--scenario", name, "--out", str(out), "--duration", "1",
                     "--save-every", "50"]) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert m["metrics"]["status"] == 0 and (out / "fig2_path.png").exists()
        cfg = m["config"]
        wall = name == "wall"
        assert cfg["obstacle.kind"] == ("wall" if wall else "circle")
        assert cfg["path.kind"] == ("line" if wall else "circle")
        assert cfg["force_mode"] == ("attractive" if name != "pattern" else "refractory")
    cfg = json.loads((tmp_path / "wall" / "metrics.json").read_text())["config"]
    assert cfg["obstacle.normal"] == [0.0, 1.0] and cfg["obstacle.center"] == [0.5, -0.53]
