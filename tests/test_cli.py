"""The ``jaxvs paper`` command writes the figures and a metrics file."""

import json

from jaxvs.cli import main


def test_paper_command_writes_figures_and_metrics(tmp_path, capsys):
    assert main(["paper", "--out", str(tmp_path), "--duration", "5", "--save-every", "20"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"fig2_path.png", "fig3_image_error.png", "fig4_parameters.png",
            "fig5_parameters.png", "torques.png", "metrics.json", "trajectory.npz"} <= names
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    info = json.loads((tmp_path / "metrics.json").read_text())
    assert info["metrics"]["status"] == 0
    assert info["config"]["duration"] == 5.0 and info["config"]["dtype"] == "float64"
    assert {"jax", "devices", "compile_s"} <= set(info["run_info"])
    assert "min clearance" in capsys.readouterr().out


def test_paper_command_reports_bad_input(tmp_path, capsys):
    assert main(["paper", "--out", str(tmp_path), "--dt", "0.02"]) == 2
    err = capsys.readouterr().err
    assert "dt=0.02 s is too large" in err
    assert not any(tmp_path.iterdir())
