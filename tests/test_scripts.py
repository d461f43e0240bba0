"""The command lines (sweeps/*.py, ``jaxvs paper``) with bad input: each case gets its exact
message and exit code before anything is simulated, and leaves what was computed before in
place (docs/bad_inputs.md lists the same cases). The scripts run in-process as a user runs
them (``runpy`` with ``sys.argv``, tests/helpers.py); a tripwire on every simulating entry
point (the study engine's compiled programs and replays, ``jaxvs.simulate``, the tuner, the
sensitivity study's Jacobians) fails a case that would simulate.
"""

from __future__ import annotations

import json
import os
import re
import runpy
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from helpers import ROOT, SCRIPTS, bad_input_paths, run_script, script_namespace, set_tripwire

import jaxvs
from jaxvs.cli import paper as cli


@pytest.fixture(autouse=True)
def _restore(monkeypatch):
    """start() sets XLA_FLAGS and the warning format; undo both after each test."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)


@pytest.fixture
def tripwire(monkeypatch):
    """Any simulation fails the test."""
    set_tripwire(monkeypatch)


def _run(script, argv):
    """The exit code of a script run as ``python sweeps/SCRIPT.py ARGV``, or of ``jaxvs``."""
    if script == "jaxvs":
        try:
            return cli.main(argv)
        except SystemExit as exc:
            return exc.code
    return run_script(script, argv)


# (id, script, argv, exact last line of stderr); the argv and message may use FILE, OUT, RO.
MC = ["--host-devices", "1", "--out", "OUT"]
GG = MC
TG = ["--out", "OUT"]
CASES = [
    # Monte Carlo
    ("mc check-step 1", "monte_carlo", MC + ["--check-step", "1"],
     "monte_carlo.py: error: argument --check-step: must be an integer >= 2 or 0, got '1'"),
    ("mc check-step -2", "monte_carlo", MC + ["--check-step", "-2"],
     "monte_carlo.py: error: argument --check-step: must be an integer >= 2 or 0, got '-2'"),
    ("mc zone-margin nan", "monte_carlo", MC + ["--zone-margin", "nan"],
     "monte_carlo.py: error: argument --zone-margin: must be a finite number, got 'nan'"),
    ("mc zone-margin -0.01", "monte_carlo", MC + ["--zone-margin", "-0.01"],
     "monte_carlo.py: error: argument --zone-margin: must be a number >= 0, got '-0.01'"),
    ("mc runs 0", "monte_carlo", MC + ["--runs", "0"],
     "monte_carlo.py: error: argument --runs: must be an integer >= 1, got '0'"),
    ("mc runs 1.5", "monte_carlo", MC + ["--runs", "1.5"],
     "monte_carlo.py: error: argument --runs: must be an integer, got '1.5'"),
    ("mc chunk 0", "monte_carlo", MC + ["--chunk", "0"],
     "monte_carlo.py: error: argument --chunk: must be an integer >= 1, got '0'"),
    ("mc duration 0", "monte_carlo", MC + ["--duration", "0"],
     "monte_carlo.py: error: argument --duration: must be a number > 0, got '0'"),
    ("mc duration not whole steps", "monte_carlo", MC + ["--duration", "0.0015"],
     "monte_carlo.py: error: argument --duration/--dt: duration must be a whole number of "
     "steps (>= 1) of dt=0.001, got duration=0.0015"),
    ("mc dt nan", "monte_carlo", MC + ["--dt", "nan"],
     "monte_carlo.py: error: argument --dt: must be a finite number, got 'nan'"),
    ("mc dt too large", "monte_carlo", MC + ["--dt", "0.05"],
     "error: --duration/--dt: dt=0.05 s is too large for the filter "
     "poles of gains.b0/gains.b1 (fastest |pole| 200 rad/s): dt * pole must lie in the rk4 "
     "stability region (for real poles dt < 2.785 / |pole|)"),
    ("mc spread -1", "monte_carlo", MC + ["--spread", "-1"],
     "monte_carlo.py: error: argument --spread: must be a number >= 0, got '-1'"),
    ("mc spread makes a sample invalid", "monte_carlo",
     MC + ["--spread", "6", "--runs", "20", "--duration", "1"],
     "error: run 2: plant.lc2 must be > 0, got min -0.0180339"),
    ("mc seed -1", "monte_carlo", MC + ["--seed", "-1"],
     "monte_carlo.py: error: argument --seed: must be an integer in [0, 2147483646], got '-1'"),
    ("mc worst -1", "monte_carlo", MC + ["--worst", "-1"],
     "monte_carlo.py: error: argument --worst: must be an integer >= 0, got '-1'"),
    ("mc save-every 0", "monte_carlo", MC + ["--save-every", "0"],
     "monte_carlo.py: error: argument --save-every: must be an integer >= 1, got '0'"),
    ("mc save-every above steps", "monte_carlo", MC + ["--duration", "2", "--save-every", "5000"],
     "monte_carlo.py: error: argument --save-every: at most the number of steps (--duration / "
     "--dt = 2000), got 5000"),
    ("mc traj-runs not integers", "monte_carlo", MC + ["--traj-runs", "5,x"],
     "monte_carlo.py: error: argument --traj-runs: must be comma-separated integers, got '5,x'"),
    ("mc traj-runs out of range", "monte_carlo", MC + ["--runs", "40", "--traj-runs", "3,40"],
     "monte_carlo.py: error: argument --traj-runs: run indices must lie in [0, 40) (--runs), "
     "got [40]"),
    ("mc max-chunks -1", "monte_carlo", MC + ["--max-chunks", "-1"],
     "monte_carlo.py: error: argument --max-chunks: must be an integer >= 0, got '-1'"),
    ("mc host-devices 0", "monte_carlo", ["--host-devices", "0", "--out", "OUT"],
     "monte_carlo.py: error: argument --host-devices: must be an integer >= 1, got '0'"),
    ("mc resume and overwrite", "monte_carlo", MC + ["--resume", "--overwrite"],
     "monte_carlo.py: error: argument --overwrite: not allowed with argument --resume"),
    ("mc coordinator without distributed", "monte_carlo", MC + ["--coordinator", "h:1"],
     "monte_carlo.py: error: --coordinator needs --distributed"),
    ("mc bad coordinator", "monte_carlo", MC + ["--distributed", "--coordinator", "host"],
     "monte_carlo.py: error: --coordinator must be HOST:PORT, got 'host'"),
    ("mc process-id too large", "monte_carlo",
     MC + ["--distributed", "--num-processes", "2", "--process-id", "2"],
     "monte_carlo.py: error: --process-id must be < --num-processes (2), got 2"),
    ("mc out is a file", "monte_carlo", ["--host-devices", "1", "--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("mc out under a file", "monte_carlo", ["--host-devices", "1", "--out", "FILE/sub"],
     "error: --out FILE/sub: cannot create the folder (Not a directory)"),
    ("mc out read-only", "monte_carlo", ["--host-devices", "1", "--out", "RO"],
     "error: --out RO: the folder is not writable (Permission denied)"),
    ("mc out empty", "monte_carlo", ["--host-devices", "1", "--out", ""],
     "error: --out '': an empty path; give the folder for the results (an empty path "
     "would write them into the current directory)"),
    ("mc out holds other files", "monte_carlo", ["--host-devices", "1", "--out", "OTHER"],
     "error: --out OTHER: holds files that no jaxvs command writes (notes.txt); results "
     "go into a folder of their own: give a new or empty folder"),
    # gain grid
    ("grid unknown gain", "gain_grid", GG + ["--axis", "Kp=1,2"],
     "gain_grid.py: error: argument --axis: unknown field name 'Kp': give a gain (Lambda, "
     "K, Gamma, L, Mm, Bb, Kk, b0, b1; matrices and vectors also as e.g. 'K[0]', "
     "'Kk[1]'), a leaf of the control law AdaptiveLaw (controller.Lambda, controller.K, "
     "controller.Gamma, controller.L, controller.theta_hat0) or another array leaf of the "
     "scenario by its dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', "
     "'actuator.tau_max[0]', 'plant.m1')"),
    ("grid axis twice", "gain_grid", GG + ["--axis", "K=1,2", "--axis", "K=3"],
     "gain_grid.py: error: argument --axis: axis K given twice"),
    ("grid axes set one entry", "gain_grid", GG + ["--axis", "K=1", "--axis", "K[0]=2"],
     "gain_grid.py: error: argument --axis: grid axes 'K' and 'K[0]' set the same entry"),
    ("grid axis without range", "gain_grid", GG + ["--axis", "K"],
     "gain_grid.py: error: argument --axis: must be NAME=RANGE, got 'K'"),
    ("grid empty range", "gain_grid", GG + ["--axis", "K=log:1:10:0"],
     "gain_grid.py: error: argument --axis: empty range 'log:1:10:0'"),
    ("grid non-finite value", "gain_grid", GG + ["--axis", "K=nan"],
     "gain_grid.py: error: argument --axis: grid axis 'K' has non-finite values: [nan]"),
    ("grid invalid point", "gain_grid", GG + ["--axis", "K=0,100"],
     "error: --axis: grid point 0 {'K': 0.0}: controller.K must be positive definite "
     "(eigenvalues of its symmetric part > 0), got min eigenvalue 0"),
    ("grid unknown metric", "gain_grid", GG + ["--metric", "foo"],
     "gain_grid.py: error: argument --metric: invalid choice: 'foo' (choose from 'ise', "
     "'max_err', 'min_clearance', 'max_tau', 'param_error', 'effort', 'zone_penalty')"),
    ("grid mc-runs -1", "gain_grid", GG + ["--mc-runs", "-1"],
     "gain_grid.py: error: argument --mc-runs: must be an integer >= 0, got '-1'"),
    ("grid spread without mc-runs", "gain_grid", GG + ["--spread", "2"],
     "gain_grid.py: error: argument --spread: needs --mc-runs >= 1 (the grid runs the nominal "
     "scenario otherwise)"),
    ("grid check-step 1", "gain_grid", GG + ["--check-step", "1"],
     "gain_grid.py: error: argument --check-step: must be an integer >= 2 or 0, got '1'"),
    ("grid zone-margin nan", "gain_grid", GG + ["--zone-margin", "nan"],
     "gain_grid.py: error: argument --zone-margin: must be a finite number, got 'nan'"),
    ("grid arm index out of range", "gain_grid",
     GG + ["--scenario", "three_link", "--axis", "K[3]=1,2"],
     "error: --axis: index 3 out of range for controller.K (size 3: indices 0 to 2) in "
     "'K[3]'"),
    ("grid arm paper field", "gain_grid",
     GG + ["--scenario", "three_link", "--axis", "plant.m1=20,25"],
     "error: --axis: unknown field name 'plant.m1': give a gain (Lambda, K, Gamma, L, Mm, "
     "Bb, Kk, b0, b1; matrices and vectors also as e.g. 'K[0]', 'Kk[1]'), a leaf of the "
     "control law AdaptiveLaw (controller.Lambda, controller.K, controller.Gamma, "
     "controller.L, controller.theta_hat0) or another array leaf of the scenario by its "
     "dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', 'actuator.tau_max[0]', "
     "'plant.m[2]'); plant.m1 is a field of the paper's 2-link Plant: this scenario's "
     "plant is a 3-link PlanarArm, whose fields are plant.l, plant.m, plant.lc, plant.I, "
     "plant.gravity, plant.payload, plant.payload_step, plant.payload_time, "
     "plant.friction_viscous, plant.friction_coulomb (plant.l, plant.m, plant.lc, plant.I "
     "and the friction have 3 entries: e.g. 'plant.m[2]' for link 3, 'plant.m' for every "
     "link)"),
    ("grid paper arm field", "gain_grid", GG + ["--axis", "plant.m[2]=1,2"],
     "gain_grid.py: error: argument --axis: unknown field name 'plant.m[2]': give a gain "
     "(Lambda, K, Gamma, L, Mm, Bb, Kk, b0, b1; matrices and vectors also as e.g. 'K[0]', "
     "'Kk[1]'), a leaf of the control law AdaptiveLaw (controller.Lambda, controller.K, "
     "controller.Gamma, controller.L, controller.theta_hat0) or another array leaf of the "
     "scenario by its dotted name (e.g. 'sensor.frame_rate', 'sensor.latency', "
     "'actuator.tau_max[0]', 'plant.m1'); plant.m is a field of a planar n-link arm "
     "(jaxvs.PlanarArm, docs/model.md §14): this scenario's plant is the paper's Plant, "
     "whose fields are plant.m1, plant.m2, plant.lc1, plant.lc2, plant.I1, plant.I2, "
     "plant.l1, plant.l2, plant.gravity, plant.payload, plant.payload_step, "
     "plant.payload_time, plant.friction_viscous, plant.friction_coulomb"),
    ("grid arm axis sampled", "gain_grid",
     GG + ["--scenario", "three_link", "--axis", "plant.m[2]=2,3", "--mc-runs", "2"],
     "error: grid axis 'plant.m[2]' sets plant.m, which the uncertainty model samples: drop "
     "one of them"),
    ("grid out is a file", "gain_grid", ["--host-devices", "1", "--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("grid out read-only", "gain_grid", ["--host-devices", "1", "--out", "RO"],
     "error: --out RO: the folder is not writable (Permission denied)"),
    # gain tuning
    ("tune unknown gain", "tune_gains", TG + ["--tune", "Kp"],
     "error: --tune 'Kp': unknown gain name 'Kp'; tunable gains are Lambda, K, Gamma, L, "
     "Mm, Bb, Kk, b0, b1, or a leaf of the control law AdaptiveLaw by its dotted name "
     "(controller.Lambda, controller.K, controller.Gamma, controller.L, "
     "controller.theta_hat0)"),
    ("tune gain twice", "tune_gains", TG + ["--tune", "Lambda,Lambda"],
     "error: --tune 'Lambda,Lambda': tune names a gain twice: ['Lambda', 'Lambda']"),
    ("tune nothing", "tune_gains", TG + ["--tune", ""],
     "error: --tune '': tune must name at least one gain of Lambda, K, Gamma, L, Mm, Bb, "
     "Kk, b0, b1, or a leaf of the control law AdaptiveLaw by its dotted name "
     "(controller.Lambda, controller.K, controller.Gamma, controller.L, "
     "controller.theta_hat0)"),
    ("tune spread 120", "tune_gains", TG + ["--spread", "120"],
     "tune_gains.py: error: argument --spread: must be a number <= 99, got '120'"),
    ("tune spread -5", "tune_gains", TG + ["--spread", "-5"],
     "tune_gains.py: error: argument --spread: must be a number >= 0, got '-5'"),
    ("tune horizon 0", "tune_gains", TG + ["--horizon", "0"],
     "tune_gains.py: error: argument --horizon: must be a number > 0, got '0'"),
    ("tune horizon not whole steps", "tune_gains", TG + ["--horizon", "0.0015"],
     "error: --horizon 0.0015: duration must be a whole number of steps (>= 1) of dt=0.001, "
     "got duration=0.0015"),
    ("tune w-ise -1", "tune_gains", TG + ["--w-ise", "-1"],
     "tune_gains.py: error: argument --w-ise: must be a number >= 0, got '-1'"),
    ("tune w-effort inf", "tune_gains", TG + ["--w-effort", "inf"],
     "tune_gains.py: error: argument --w-effort: must be a finite number, got 'inf'"),
    ("tune w-zone nan", "tune_gains", TG + ["--w-zone", "nan"],
     "tune_gains.py: error: argument --w-zone: must be a finite number, got 'nan'"),
    ("tune checkpoint-every -1", "tune_gains", TG + ["--checkpoint-every", "-1"],
     "tune_gains.py: error: argument --checkpoint-every: must be an integer >= 0, got '-1'"),
    ("tune checkpoint-every 1.5", "tune_gains", TG + ["--checkpoint-every", "1.5"],
     "tune_gains.py: error: argument --checkpoint-every: must be an integer, got '1.5'"),
    ("tune plot-duration 0", "tune_gains", TG + ["--plot-duration", "0"],
     "tune_gains.py: error: argument --plot-duration: must be a number > 0, got '0'"),
    ("tune plot-duration not whole steps", "tune_gains", TG + ["--plot-duration", "1.0005"],
     "error: --plot-duration 1.0005: duration must be a whole number of steps (>= 1) of "
     "dt=0.001, got duration=1.0005"),
    ("tune grid-span 1", "tune_gains", TG + ["--grid-span", "1"],
     "tune_gains.py: error: argument --grid-span: must be a number > 1, got '1'"),
    ("tune iters 0", "tune_gains", TG + ["--iters", "0"],
     "tune_gains.py: error: argument --iters: must be an integer >= 1, got '0'"),
    ("tune batch 0", "tune_gains", TG + ["--batch", "0"],
     "tune_gains.py: error: argument --batch: must be an integer >= 1, got '0'"),
    ("tune lr 0", "tune_gains", TG + ["--lr", "0"],
     "tune_gains.py: error: argument --lr: must be a number > 0, got '0'"),
    ("tune clip inf", "tune_gains", TG + ["--clip", "inf"],
     "tune_gains.py: error: argument --clip: must be a finite number, got 'inf'"),
    ("tune held-out seed = seed", "tune_gains", TG + ["--heldout-seed", "0"],
     "tune_gains.py: error: argument --heldout-seed: must differ from --seed (held-out "
     "plants)"),
    ("tune seed + 1000 too large", "tune_gains", TG + ["--seed", "2147483000"],
     "tune_gains.py: error: argument --heldout-seed: --seed + 1000 is above 2147483647; give "
     "--heldout-seed"),
    ("tune out is a file", "tune_gains", ["--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("tune out under a file", "tune_gains", ["--out", "FILE/sub"],
     "error: --out FILE/sub: cannot create the folder (Not a directory)"),
    ("tune out read-only", "tune_gains", ["--out", "RO"],
     "error: --out RO: the folder is not writable (Permission denied)"),
    ("tune out empty", "tune_gains", ["--out", ""],
     "error: --out '': an empty path; give the folder for the results (an empty path "
     "would write them into the current directory)"),
    ("tune out holds other files", "tune_gains", ["--out", "OTHER"],
     "error: --out OTHER: holds files that no jaxvs command writes (notes.txt); results "
     "go into a folder of their own: give a new or empty folder"),
    ("tune docs is a file", "tune_gains", TG + ["--docs", "FILE"],
     "error: --docs FILE: exists and is not a folder"),
    # the other sweep scripts: the shared option types and checks, --out before any study
    ("camera runs 0", "camera_study", MC + ["--runs", "0"],
     "camera_study.py: error: argument --runs: must be an integer >= 1, got '0'"),
    ("camera pixel-noise -1", "camera_study", MC + ["--pixel-noise", "-1"],
     "camera_study.py: error: argument --pixel-noise: must be a number >= 0, got '-1'"),
    ("camera control-period nan", "camera_study", MC + ["--control-period", "nan"],
     "camera_study.py: error: argument --control-period: must be a finite number, got 'nan'"),
    ("camera latency-rate 0", "camera_study", MC + ["--latency-rate", "0"],
     "camera_study.py: error: argument --latency-rate: must be a number > 0, got '0'"),
    ("camera control-period not a multiple of dt", "camera_study",
     MC + ["--control-period", "0.0015"],
     "camera_study.py: error: argument --control-period: 0.0015 s (1.5 ms) is not a whole "
     "multiple of --dt (0.001 s = 1 ms); give a multiple of --dt (e.g. 0.001 or 0.002) or "
     "another --dt"),
    ("camera 30 Hz frames", "camera_study", MC + ["--frame-rates", "50,30"],
     "error: frame rate 30 Hz: its period 1/30 s = 33.33 ms is not a whole number of control "
     "periods (1 ms); use 30.303 Hz (33 ms frames), or a --control-period that divides it"),
    ("camera duration not whole steps", "camera_study", MC + ["--duration", "0.0015"],
     "camera_study.py: error: argument --duration/--dt: duration must be a whole number of "
     "steps (>= 1) of dt=0.001, got duration=0.0015"),
    ("camera out is a file", "camera_study", ["--host-devices", "1", "--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("compare runs 0", "compare_controllers", MC + ["--runs", "0"],
     "compare_controllers.py: error: argument --runs: must be an integer >= 1, got '0'"),
    ("compare check-step 1", "compare_controllers", MC + ["--check-step", "1"],
     "compare_controllers.py: error: argument --check-step: must be an integer >= 2 or 0, "
     "got '1'"),
    ("compare speeds 0,1", "compare_controllers", MC + ["--speeds", "0,1"],
     "error: --speeds must be finite numbers > 0 (rad/s), got '0,1'"),
    ("compare num-processes without distributed", "compare_controllers",
     MC + ["--num-processes", "2"],
     "compare_controllers.py: error: --num-processes needs --distributed"),
    ("compare out is a file", "compare_controllers", ["--host-devices", "1", "--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("compare out read-only", "compare_controllers", ["--host-devices", "1", "--out", "RO"],
     "error: --out RO: the folder is not writable (Permission denied)"),
    ("theory runs 0", "theory_check", TG + ["--runs", "0"],
     "theory_check.py: error: argument --runs: must be an integer in [1, 100000], got '0'"),
    ("theory duration 3", "theory_check", TG + ["--duration", "3"],
     "theory_check.py: error: argument --duration: must be a number > 4, got '3'"),
    ("theory save-every 1000", "theory_check", TG + ["--save-every", "1000"],
     "theory_check.py: error: argument --save-every: 1000 leaves 20 saved samples over 20 s; "
     "at least 40 are needed (a late window of >= 10)"),
    ("theory out is a file", "theory_check", ["--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("theory out empty", "theory_check", ["--out", ""],
     "error: --out '': an empty path; give the folder for the results (an empty path "
     "would write them into the current directory)"),
    ("theory out holds other files", "theory_check", ["--out", "OTHER"],
     "error: --out OTHER: holds files that no jaxvs command writes (notes.txt); results "
     "go into a folder of their own: give a new or empty folder"),
    ("sensitivity runs 3", "sensitivity", MC + ["--runs", "3"],
     "sensitivity.py: error: argument --runs: must be a power of two >= 2 (Sobol' balance), "
     "got 3"),
    ("sensitivity confidence 1", "sensitivity", MC + ["--confidence", "1"],
     "sensitivity.py: error: argument --confidence: must lie in (0, 1), got 1"),
    ("sensitivity dt no divisor of the control period", "sensitivity", MC + ["--dt", "0.0004"],
     "error: --duration/--dt (realistic preset): control_period=0.001 s must be a whole "
     "multiple of dt=0.0004 s and divide duration=8.0 s"),
    ("sensitivity out is a file", "sensitivity", ["--host-devices", "1", "--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("tune_realistic spread 120", "tune_realistic", TG + ["--spread", "120"],
     "tune_realistic.py: error: argument --spread: must be a number <= 99, got '120'"),
    ("tune_realistic horizons not numbers", "tune_realistic", TG + ["--horizons", "1.5,x"],
     "tune_realistic.py: error: argument --horizons: must be comma-separated numbers, got "
     "'1.5,x'"),
    ("tune_realistic horizon not whole steps", "tune_realistic", TG + ["--horizons", "1.0005"],
     "error: --horizons 1.0005: duration must be a whole number of steps (>= 1) of dt=0.001, "
     "got duration=1.0005"),
    ("tune_realistic unknown gain", "tune_realistic", TG + ["--tune", "Kp"],
     "error: --tune 'Kp': unknown gain name 'Kp'; tunable gains are Lambda, K, Gamma, L, "
     "Mm, Bb, Kk, b0, b1, or a leaf of the control law AdaptiveLaw by its dotted name "
     "(controller.Lambda, controller.K, controller.Gamma, controller.L, "
     "controller.theta_hat0)"),
    ("tune_realistic out is a file", "tune_realistic", ["--out", "FILE"],
     "error: --out FILE: exists and is not a folder"),
    ("tune_realistic out read-only", "tune_realistic", ["--out", "RO"],
     "error: --out RO: the folder is not writable (Permission denied)"),
    # --scenario and the update form of the digital controller (docs/model.md §11)
    ("mc unknown scenario", "monte_carlo", MC + ["--scenario", "lab"],
     "monte_carlo.py: error: argument --scenario: invalid choice: 'lab' (choose from 'paper', "
     "'realistic', 'contour', 'wall', 'pattern', 'three_link')"),
    ("mc unknown control-update", "monte_carlo", MC + ["--control-update", "rk5"],
     "monte_carlo.py: error: argument --control-update: invalid choice: 'rk5' (choose from "
     "'rk4', 'rk4_held', 'euler')"),
    ("mc control-update of a continuous loop", "monte_carlo", MC + ["--control-update", "euler"],
     "error: --control-update euler: the paper scenario runs the continuous loop "
     "(control_period = 0), where the update form of a digital controller's states changes "
     "nothing; give a scenario with a digital controller (e.g. --scenario realistic, "
     "docs/model.md §11)"),
    ("mc realistic dt no divisor of the control period", "monte_carlo",
     MC + ["--scenario", "realistic", "--dt", "0.0004"],
     "error: --duration/--dt: control_period=0.001 s must be a whole multiple of dt=0.0004 s "
     "and divide duration=20.0 s"),
    ("grid control-update of a continuous loop", "gain_grid",
     GG + ["--scenario", "contour", "--control-update", "rk4_held"],
     "error: --control-update rk4_held: the contour scenario runs the continuous loop "
     "(control_period = 0), where the update form of a digital controller's states changes "
     "nothing; give a scenario with a digital controller (e.g. --scenario realistic, "
     "docs/model.md §11)"),
    ("tune scenario realistic", "tune_gains", TG + ["--scenario", "realistic"],
     "tune_gains.py: error: argument --scenario: invalid choice: 'realistic' (choose from "
     "'paper', 'contour', 'wall', 'three_link')"),
    ("camera unknown control-updates", "camera_study", MC + ["--control-updates", "rk4,rk5"],
     "camera_study.py: error: argument --control-updates: must be a comma-separated list of "
     "distinct names from rk4, rk4_held, euler, got 'rk4,rk5'"),
    ("camera control-updates twice", "camera_study", MC + ["--control-updates", "euler,euler"],
     "camera_study.py: error: argument --control-updates: must be a comma-separated list of "
     "distinct names from rk4, rk4_held, euler, got 'euler,euler'"),
    ("compare unknown control-updates", "compare_controllers",
     MC + ["--control-updates", "heun"],
     "compare_controllers.py: error: argument --control-updates: must be a comma-separated "
     "list of distinct names from rk4, rk4_held, euler, got 'heun'"),
    ("compare control-updates without the realistic setting", "compare_controllers",
     MC + ["--settings", "ideal", "--control-updates", "rk4,euler"],
     "compare_controllers.py: error: argument --control-updates: the ideal setting runs the "
     "continuous loop (no digital controller); give --settings realistic or ideal,realistic"),
    ("compare set control_update", "compare_controllers",
     MC + ["--set", "realistic:control_update=euler"],
     "error: --set control_update: set by --control-updates (the update forms of the "
     "realistic setting)"),
    ("sensitivity control-update of the paper preset", "sensitivity",
     MC + ["--preset", "paper", "--control-update", "euler"],
     "sensitivity.py: error: argument --control-update: the paper preset runs the continuous "
     "loop; give --preset realistic or both"),
    ("sensitivity unknown control-update", "sensitivity", MC + ["--control-update", "rk5"],
     "sensitivity.py: error: argument --control-update: invalid choice: 'rk5' (choose from "
     "'rk4', 'rk4_held', 'euler')"),
    ("sensitivity arm realistic preset", "sensitivity",
     MC + ["--scenario", "three_link", "--preset", "realistic"],
     "sensitivity.py: error: argument --preset: the realistic preset puts the paper arm's "
     "hardware (torque limits and friction of two joints, docs/model.md §11) on the task, and "
     "--scenario three_link is a planar arm (docs/model.md §14); give --preset paper"),
    ("sensitivity arm control-update", "sensitivity",
     MC + ["--scenario", "three_link", "--control-update", "euler"],
     "sensitivity.py: error: argument --control-update: the paper preset runs the continuous "
     "loop; give another --scenario (--scenario three_link, a planar arm, has the paper preset "
     "only)"),
    ("tune_realistic unknown control-update", "tune_realistic",
     TG + ["--control-update", "midpoint"],
     "tune_realistic.py: error: argument --control-update: invalid choice: 'midpoint' "
     "(choose from 'rk4', 'rk4_held', 'euler')"),
    ("tune_realistic one form to tune over", "tune_realistic",
     TG + ["--tune-control-updates", "euler"],
     "tune_realistic.py: error: argument --tune-control-updates: give at least two update "
     "forms (one form is --control-update)"),
    ("tune_realistic no evaluation form", "tune_realistic", TG + ["--eval-control-updates", ""],
     "tune_realistic.py: error: argument --eval-control-updates: must be a comma-separated "
     "list of distinct names from rk4, rk4_held, euler, got ''"),
    ("tune_realistic diagnosis forms without the diagnosis", "tune_realistic",
     TG + ["--no-diagnose", "--diagnose-control-updates", "euler"],
     "tune_realistic.py: error: argument --diagnose-control-updates: not allowed with "
     "--no-diagnose"),
    # jaxvs paper (jaxvs/cli/paper.py)
    ("paper dt 0", "jaxvs", ["paper", "--out", "OUT", "--dt", "0"],
     "jaxvs: error: --dt must be a positive finite number of seconds, got 0"),
    ("paper duration -1", "jaxvs", ["paper", "--out", "OUT", "--duration", "-1"],
     "jaxvs: error: --duration must be a positive finite number of seconds, got -1"),
    ("paper duration nan", "jaxvs", ["paper", "--out", "OUT", "--duration", "nan"],
     "jaxvs: error: --duration must be a positive finite number of seconds, got nan"),
    ("paper duration not whole steps", "jaxvs", ["paper", "--out", "OUT", "--duration", "1.0005"],
     "jaxvs: error: duration must be a whole number of steps (>= 1) of dt=0.001, got "
     "duration=1.0005"),
    ("paper dt too large", "jaxvs", ["paper", "--out", "OUT", "--dt", "0.05"],
     "jaxvs: error: dt=0.05 s is too large for the filter poles of gains.b0/gains.b1 (fastest "
     "|pole| 200 rad/s): dt * pole must lie in the rk4 stability region (for real poles dt < "
     "2.785 / |pole|)"),
    ("paper save-every 0", "jaxvs", ["paper", "--out", "OUT", "--save-every", "0"],
     "jaxvs: error: --save-every must be an integer >= 1, got 0"),
    ("paper save-every above steps", "jaxvs",
     ["paper", "--out", "OUT", "--duration", "1", "--save-every", "5000"],
     "jaxvs: error: --save-every must be at most the number of steps (--duration / --dt = "
     "1000), got 5000"),
    ("paper save-every 1.5", "jaxvs", ["paper", "--out", "OUT", "--save-every", "1.5"],
     "jaxvs paper: error: argument --save-every: must be an integer, got '1.5'"),
    ("paper dtype float16", "jaxvs", ["paper", "--out", "OUT", "--dtype", "float16"],
     "jaxvs paper: error: argument --dtype: invalid choice: 'float16' (choose from "
     "'float32', 'float64')"),
    ("paper out is a file", "jaxvs", ["paper", "--out", "FILE"],
     "jaxvs: error: --out FILE: exists and is not a folder"),
    ("paper out read-only", "jaxvs", ["paper", "--out", "RO"],
     "jaxvs: error: --out RO: the folder is not writable (Permission denied)"),
    ("paper out empty", "jaxvs", ["paper", "--out", ""],
     "jaxvs: error: --out '': an empty path; give the folder for the results (an empty path "
     "would write them into the current directory)"),
    ("paper out holds other files", "jaxvs", ["paper", "--out", "OTHER"],
     "jaxvs: error: --out OTHER: holds files that no jaxvs command writes (notes.txt); results "
     "go into a folder of their own: give a new or empty folder"),
]


SLOW_CASES = {"mc spread makes a sample invalid"}  # the sampler's first compile (~20 s)


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c[0] in SLOW_CASES
                                  else c for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_before_simulating(case, tmp_path, capsys, tripwire):
    _, script, argv, message = case
    paths = bad_input_paths(tmp_path)
    if "RO" in " ".join(argv) and paths["RO"] is None:
        pytest.skip("no read-only folder here")

    def sub(text):
        for k, v in paths.items():
            text = text.replace(k, v or k)
        return text

    code = _run(script, [sub(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err and err[-1] == sub(message)
    out = Path(paths["OUT"])
    assert not (out / "chunks").exists() and not (out / "summary.json").exists()


@pytest.mark.parametrize("script", ["monte_carlo", "jaxvs"])
def test_the_current_directory_with_other_files_is_refused(tmp_path, capsys, tripwire,
                                                           monkeypatch, script):
    paths = bad_input_paths(tmp_path)
    monkeypatch.chdir(paths["OTHER"])
    argv = ["paper", "--out", "."] if script == "jaxvs" else ["--host-devices", "1", "--out", "."]
    assert _run(script, argv) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        ("jaxvs: " if script == "jaxvs" else "") + "error: --out . (the current directory): "
        "holds files that no jaxvs command writes (notes.txt); results go into a folder of "
        "their own: give a new or empty folder")
    assert sorted(p.name for p in Path(paths["OTHER"]).iterdir()) == ["notes.txt"]


HOLD = ("import sys, time\n"
        "from jaxvs._io import acquire_lock\n"
        "acquire_lock(sys.argv[1])\n"
        "print('locked', flush=True)\n"
        "time.sleep(600)\n")


@pytest.mark.slow
@pytest.mark.parametrize("script", ["monte_carlo", "jaxvs"])
def test_a_folder_another_command_writes_to_is_refused(tmp_path, capsys, tripwire, script):
    """Two commands into one --out: the second is refused at once (exit 2), naming the
    first (pid, host, start time, command), and writes nothing."""
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        argv = (["paper", "--out", str(out)] if script == "jaxvs"
                else MC[:-1] + [str(out)])
        assert _run(script, argv) == 2
    finally:
        holder.kill()
        holder.wait()
    err = capsys.readouterr().err.strip().splitlines()[-1]
    prefix = "jaxvs: " if script == "jaxvs" else ""
    assert re.fullmatch(rf"{prefix}error: --out {re.escape(str(out))}: another command is "
                        rf"writing to this folder \(pid {holder.pid} on host "
                        rf"{re.escape(socket.gethostname())}, started [\dT:Z-]+, command .*"
                        rf"\); wait for it to end, or give another --out", err), err
    assert sorted(p.name for p in out.iterdir()) == [".jaxvs-lock"]


SMALL = ["--host-devices", "1", "--runs", "10", "--chunk", "5", "--duration", "0.05",
         "--no-progress", "--no-plots", "--worst", "2"]


@pytest.mark.slow
def test_monte_carlo_script_small_run(tmp_path, capsys):
    """A whole (tiny) run: 0.05 s runs (shorter than the transient: max_err is missing and
    said to be), the step check, the replay, the files; JSON without NaN or "inf"."""
    out = tmp_path / "mc"
    assert run_script("monte_carlo", SMALL + ["--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "10 runs:" in text and "max_err p95 n/a px (runs not longer than the transient)" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["metrics"]["max_err"] is None and "transient" in s["metrics_unavailable"]["max_err"]
    assert s["nominal"]["t_fail"] is None and s["nominal"]["max_err"] is None
    assert s["worst_rule"] == jaxvs.studies.WORST_RULE and len(s["worst_runs"]) == 2
    raw = (out / "summary.json").read_text()
    assert "NaN" not in raw and '"nan"' not in raw
    assert "n/a" in (out / "percentiles.csv").read_text()
    assert s["config"]["numerics"] == jaxvs.studies.numerics()


@pytest.mark.slow
def test_bad_option_on_a_saved_study_loses_nothing(tmp_path, capsys, monkeypatch):
    """An interrupted study, then bad options on the same --out: refused before anything is
    simulated, every chunk file is left as it was; then --resume completes it, setting a
    corrupt chunk aside with a warning that names it."""
    out = tmp_path / "mc"
    argv = SMALL + ["--out", str(out), "--check-step", "0"]
    assert _run("monte_carlo", argv + ["--max-chunks", "1"]) == 3
    chunks = out / "chunks"
    saved = {p.name: p.read_bytes() for p in chunks.iterdir()}
    assert list(saved) == ["chunk_000000.npz"]
    for bad, msg in ((["--check-step", "1"], "--check-step: must be an integer >= 2 or 0"),
                     (["--seed", "7", "--resume"], "the saved study config differs in ['seed']"),
                     ([], "already holds 1 chunk files of a study; pass resume=True (--resume)")):
        assert _run("monte_carlo", argv + bad) == 2
        assert msg in capsys.readouterr().err
        assert {p.name: p.read_bytes() for p in chunks.iterdir()} == saved
    (chunks / "chunk_000001.npz").write_bytes(b"")  # an empty file where chunk 1 goes
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert run_script("monte_carlo", argv + ["--resume"]) == 0
    msgs = [str(w.message) for w in caught if issubclass(w.category, jaxvs.studies.StudyWarning)]
    assert msgs == [f"chunk file {chunks / 'chunk_000001.npz'} cannot be used (not a readable "
                    f"npz file: EOFError: No data left in file); moved it to "
                    f"chunk_000001.npz.corrupt and computing its runs 5-9 again"]
    s = json.loads((out / "summary.json").read_text())
    assert s["run_info"]["chunks_set_aside"][0]["runs"] == [5, 9]
    assert (chunks / "chunk_000000.npz").read_bytes() == saved["chunk_000000.npz"]
    assert (chunks / "chunk_000001.npz.corrupt").exists()


def test_help_texts_state_each_default_once():
    for name in SCRIPTS:
        parser = script_namespace(name)["build_parser"]()
        text = parser.format_help()
        assert "(default: None)" not in text, name
        fmt = parser._get_formatter()
        for action in parser._actions:
            if action.help:
                assert fmt._expand_help(action).count("(default") <= 1, (name, action.dest)


def test_quick_benchmark_writes_no_file_by_default():
    """bench.py --quick writes JSON only to --out; a full run defaults to the committed
    benchmarks/results.json."""
    bench = runpy.run_path(str(ROOT / "benchmarks" / "bench.py"), run_name="bench")
    assert bench["output_path"](bench["_parse"](["--quick"])) is None
    assert bench["output_path"](bench["_parse"](["--quick", "--out", "q.json"])) == "q.json"
    assert bench["output_path"](bench["_parse"]([])) == str(ROOT / "benchmarks" /
                                                            "results.json")


@pytest.mark.slow
@pytest.mark.parametrize("script", ["monte_carlo", "gain_grid"])
def test_a_study_of_the_realistic_preset_under_another_update_form(tmp_path, script):
    """--scenario realistic --control-update euler: the study's runs (its saved config) are
    the realistic preset under the Euler update of the digital controller."""
    out = tmp_path / script
    extra = (["--runs", "2", "--worst", "0"] if script == "monte_carlo"
             else ["--axis", "K=100"])
    assert _run(script, ["--host-devices", "1", "--duration", "0.1", "--chunk", "8",
                         "--check-step", "0", "--no-progress", "--no-plots", "--scenario",
                         "realistic", "--control-update", "euler", "--out", str(out),
                         *extra]) == 0
    cfg = json.loads((out / "study_config.json").read_text())
    assert cfg["base"]["control_update"] == "euler" and cfg["base"]["control_period"] == 1e-3
    assert json.loads((out / "summary.json").read_text())["config"] == cfg


@pytest.mark.slow
@pytest.mark.parametrize("script", ["monte_carlo", "tune_gains"])
def test_a_stale_lock_is_refused_or_taken_over(tmp_path, capsys, tripwire, script):
    """A lock left by a command that was killed: a study script without --resume or
    --overwrite refuses it, saying how to go on; a script with nothing to resume (the tuners,
    the Section 5 and sensitivity checks) takes it over with a warning and goes on (here to
    a bad option, checked after the folder)."""
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    holder.kill()
    holder.wait()
    stale = (rf"--out {re.escape(str(out))}: a command \(pid {holder.pid} on host .*\) ended "
             rf"without releasing the folder's lock \(that process no longer runs: it crashed "
             rf"or was killed\)")
    if script == "monte_carlo":
        assert _run(script, MC[:-1] + [str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert re.fullmatch(rf"error: {stale}; what it finished is kept: rerun with --resume .*",
                            err[-1]), err
        return
    with pytest.warns(jaxvs.studies.StudyWarning) as caught:
        assert _run(script, ["--out", str(out), "--horizon", "0.0015"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: --horizon 0.0015: duration must be a whole number"), err
    (w,) = caught
    line = warnings.formatwarning(w.message, w.category, w.filename, w.lineno)
    assert re.fullmatch(rf"warning: {stale}; taking the lock over\n", line), line


def test_every_row_of_the_bad_input_tables_is_a_case():
    """docs/bad_inputs.md's tables of commands are this file's cases and those of
    tests/test_inputs.py: every row's message is the message of a case (or of the
    current-directory test), and every case is a row."""
    from test_inputs import CASES as INPUT_CASES  # the cases of issue 29, in their own file

    text = (ROOT / "docs" / "bad_inputs.md").read_text()
    messages = {m for *_, m in CASES + INPUT_CASES} | {
        "error: --out . (the current directory): holds files that no jaxvs command writes "
        "(notes.txt); results go into a folder of their own: give a new or empty folder"}
    rows, table = [], False
    for line in text.splitlines():
        if line.startswith("| command (besides `--out OUT`) |"):
            table = True
        elif not line.startswith("|"):
            table = False
        elif table and not line.startswith("|---"):
            cell = re.split(r"(?<!\\)\|", line)[2]  # the message column
            rows.append(re.match(r"\s*`(.+?)`(?:\s|$)", cell).group(1).replace("\\|", "|"))
    assert len(rows) > 100
    missing = [r for r in rows if r not in messages]
    assert not missing, missing
    assert not messages - set(rows), sorted(messages - set(rows))  # and every case a row
