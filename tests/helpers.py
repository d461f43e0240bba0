"""What several test files share: running a script of ``sweeps/`` as a user does (in-process,
``runpy`` with ``sys.argv``), the tripwire that fails a bad-input case that would simulate,
the placeholder paths of the bad-input tables, and waiting for subprocesses with a timeout."""

from __future__ import annotations

import os
import runpy
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "sweeps"
SCRIPTS = ("monte_carlo", "gain_grid", "tune_gains", "camera_study", "compare_controllers",
           "theory_check", "sensitivity", "tune_realistic")


def run_script(name, argv):
    """The exit code of ``python sweeps/NAME.py ARGV`` run in this process
    (``runpy.run_path(..., run_name="__main__")`` with ``sys.argv`` set): 0 for a normal
    end, else the ``SystemExit`` code."""
    path = SWEEPS / f"{name}.py"
    saved = sys.argv
    sys.argv = [str(path), *map(str, argv)]
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as exc:
        return 0 if exc.code is None else exc.code
    finally:
        sys.argv = saved
    return 0


def script_namespace(name):
    """The globals of ``sweeps/NAME.py`` run as a module, not as ``__main__`` (its
    ``build_parser``, its checks)."""
    return runpy.run_path(str(SWEEPS / f"{name}.py"), run_name=f"sweeps_{name}")


def set_tripwire(monkeypatch):
    """Make every simulating entry point fail the test: the study engine's compiled programs
    and replays, ``jaxvs.simulate``, the tuner's compiled objective and its entry points,
    the sensitivity study's Jacobians."""
    import jaxvs
    import jaxvs.analysis.sensitivity as sens
    import jaxvs.sim.rollout
    import jaxvs.studies.engine as engine
    import jaxvs.tuning
    import jaxvs.tuning.objective as objective
    import jaxvs.tuning.training as training

    def boom(*args, **kwargs):
        raise AssertionError("a bad-input case started a simulation")

    monkeypatch.setattr(engine, "_programs", boom)
    monkeypatch.setattr(engine, "_traj_fn", boom)
    monkeypatch.setattr(jaxvs.sim.rollout, "simulate", boom)
    monkeypatch.setattr(jaxvs, "simulate", boom)
    monkeypatch.setattr(objective, "_jits", boom)
    monkeypatch.setattr(sens, "_jac_fn", boom)
    for name in ("tune", "evaluate", "grid_search"):
        monkeypatch.setattr(jaxvs.tuning, name, boom)
    monkeypatch.setattr(training, "tune", boom)


def writable(folder):
    try:
        fd, name = tempfile.mkstemp(dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True


def bad_input_paths(tmp_path):
    """Placeholders of the bad-input cases: FILE a regular file, OUT a fresh folder, RO a
    folder that cannot be written (a chmod 555 folder, or /sys when running as root), OTHER a
    folder holding a file of its own."""
    f = tmp_path / "file"
    f.write_text("x")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if writable(ro):  # root ignores the mode
        ro = Path("/sys")
        if not ro.is_dir() or writable(ro):
            ro = None
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("not a jaxvs file")
    return {"FILE": str(f), "OUT": str(tmp_path / "out"), "RO": None if ro is None else str(ro),
            "OTHER": str(other)}


def wait_all(procs, timeout, what="the processes"):
    """Wait for every process (its output, stdout with stderr); on a timeout stop them all
    (their own process groups) and fail with their output. Returns the outputs."""
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=timeout)[0])
    except subprocess.TimeoutExpired:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        logs = "\n----\n".join((p.communicate()[0] or "")[-3000:] for p in procs)
        pytest.fail(f"{what} did not finish within {timeout} s (a hang):\n{logs}")
    return outs
