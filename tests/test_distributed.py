"""Two processes on loopback (``jax.distributed`` over 127.0.0.1, one CPU device each) run a
Monte Carlo study with a diverging run and a gain grid with the default ``--check-step``
(the failed runs and the grid's best point re-run at dt/4: studies every process must take
part in), and must finish and write the very files one process writes.

Small on purpose: 20 runs of 1 s in chunks of 10 (8 runs per device with two processes, 16
with one: the determinism claim of docs/bad_inputs.md across per-device batch sizes and
process counts) and a 2-point grid. ``--spread 2.4`` makes run 2 diverge. Both drivers run
the Monte Carlo script and then the grid script in one interpreter (``runpy``, as ``python
sweeps/SCRIPT.py`` runs them),
with a persistent compilation cache shared by the runs, to keep the test short. A hang is a
failure after TIMEOUT seconds, not a stuck suite.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from helpers import ROOT, SWEEPS, wait_all

TIMEOUT = 300  # s per stage; the whole test takes about 60-80 s on 2 shared cores
MC = ["--runs", "20", "--chunk", "10", "--duration", "1", "--spread", "2.4"]
GRID = ["--axis", "K=50,100", "--duration", "1", "--chunk", "10"]
COMMON = ["--no-progress", "--no-plots", "--host-devices", "1"]

DRIVER = """
import json, runpy, sys
extra = json.loads(sys.argv[1])

def run(script, argv):  # as python sweeps/SCRIPT.py ARGV, in this interpreter
    sys.argv = [script, *argv]
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as exc:
        return exc.code or 0
    return 0

codes = [run({mc_script!r}, {mc!r} + ["--out", {out!r} + "/mc"] + extra),
         run({grid_script!r}, {grid!r} + ["--out", {out!r} + "/grid"] + extra)]
sys.exit(max(codes))
"""


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(out, extra, env):
    code = DRIVER.format(mc_script=str(SWEEPS / "monte_carlo.py"),
                         grid_script=str(SWEEPS / "gain_grid.py"), mc=MC + COMMON,
                         grid=GRID + COMMON, out=str(out))
    return subprocess.Popen([sys.executable, "-c", code, json.dumps(extra)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def _wait(procs):
    """Wait for every process (tests/helpers.py ``wait_all``); each must end with 0."""
    outs = wait_all(procs, TIMEOUT)
    for p, o in zip(procs, outs):
        assert p.returncode == 0, o[-4000:]
    return outs


def _summary(path):
    s = json.loads(path.read_text())
    s.pop("run_info")
    s["config"].pop("chunk")  # the only config entry that is allowed to differ
    return s


@pytest.mark.slow
def test_two_processes_write_what_one_process_writes(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.pop("XLA_FLAGS", None)
    one, two = tmp_path / "one", tmp_path / "two"
    (out_one,) = _wait([_start(one, [], env)])
    port = _free_port()
    outs = _wait([_start(two, ["--distributed", "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)], env)
                  for i in range(2)])
    assert "1 run that failed at dt = 0.001 s" in out_one  # the step check had work to do
    for study, table in (("mc", "runs.csv"), ("grid", "points.csv"), ("grid", "runs.csv")):
        assert (two / study / table).read_bytes() == (one / study / table).read_bytes(), table
        assert _summary(two / study / "summary.json") == _summary(one / study / "summary.json")
    info = json.loads((two / "mc" / "summary.json").read_text())["run_info"]
    assert info["process_count"] == 2 and info["timings"]["per_device_batch"] == 8
    assert json.loads((one / "mc" / "summary.json").read_text())["run_info"]["timings"][
        "per_device_batch"] == 16
    assert "step check: best point" in outs[0]  # process 0 reports; process 1 is quiet
    assert "step check" not in outs[1] and "Traceback" not in outs[1]
    assert sorted(p.name for p in (two / "mc" / "chunks").iterdir()) == [
        "chunk_000000.npz", "chunk_000001.npz"]


@pytest.mark.parametrize("case", ["saved config differs", "different options"])
def test_a_bad_input_stops_both_processes_with_one_message(tmp_path, case):
    """A resume whose saved config differs (process 0 finds it) or processes started with
    different options: both processes stop at once, exit 2, with the same message (not a
    Gloo error or a hang)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    out = tmp_path / "mc"
    if case == "saved config differs":
        (out / "chunks").mkdir(parents=True)
        (out / "study_config.json").write_text(json.dumps({"study": "monte_carlo", "seed": 9}))
        (out / ".jaxvs-folder.json").write_text(json.dumps({"command": "monte_carlo"}))
        extra = [["--resume"], ["--resume"]]
        message = f"error: cannot resume in {out}: the saved study config differs in"
    else:
        extra = [[], ["--seed", "1"]]
        message = ("error: the processes were started with different options; give every "
                   "process the same options (only --process-id differs)")
    port = _free_port()
    procs = [subprocess.Popen(
        [sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), *MC, *COMMON, *extra[i],
         "--out", str(out), "--distributed", "--coordinator", f"127.0.0.1:{port}",
         "--num-processes", "2", "--process-id", str(i)], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        for i in range(2)]
    outs = wait_all(procs, TIMEOUT, what=f"{case}: the processes")
    for p, o in zip(procs, outs):
        assert p.returncode == 2, o[-3000:]
        assert message in o and "Traceback" not in o


@pytest.mark.slow
def test_a_lost_process_stops_the_other_with_one_message(tmp_path):
    """Process 1 is killed (SIGKILL) once chunk 1 is written: process 0 stops with one
    message naming process 1 and saying that the finished chunks are kept and --resume
    continues, exit 1 (before: a Gloo traceback, then jax's shutdown barrier gave up with a
    C++ fatal error after 83 s, exit 134); it releases the folder's lock, and a resume in one
    process completes the study from the chunks kept."""
    from jaxvs._io import LOCK_NAME
    from jaxvs.studies import watchdog

    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.pop("XLA_FLAGS", None)
    out = tmp_path / "mc"
    argv = [sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), "--runs", "64", "--chunk",
            "8", "--duration", "1", "--check-step", "0", "--worst", "0", *COMMON, "--out",
            str(out)]
    port = _free_port()
    procs = [subprocess.Popen(argv + ["--distributed", "--coordinator", f"127.0.0.1:{port}",
                                      "--num-processes", "2", "--process-id", str(i)],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, start_new_session=True)
             for i in range(2)]
    try:
        t0 = time.monotonic()
        while not (out / "chunks" / "chunk_000001.npz").exists():
            assert procs[0].poll() is None and time.monotonic() - t0 < TIMEOUT, \
                procs[0].communicate()[0][-3000:]
            time.sleep(0.1)
        os.killpg(procs[1].pid, signal.SIGKILL)
        text = procs[0].communicate(timeout=TIMEOUT)[0]
    except subprocess.TimeoutExpired:
        pytest.fail("process 0 did not stop after process 1 was killed (a hang)")
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert procs[0].returncode == watchdog.EXIT_LOST, text[-3000:]
    lines = [ln for ln in text.splitlines() if "error" in ln.lower()]
    assert lines == [f"error: process 1 of 2 is lost (no heartbeat for {watchdog.TIMEOUT_S:g} "
                     f"s: it crashed, was killed, or its host or network failed); process 0 "
                     f"stops too. The finished chunks are kept in {out}: start every process "
                     f"again with --resume to continue"], text[-3000:]
    assert "Traceback" not in text and "Terminating process" not in text
    kept = sorted(p.name for p in (out / "chunks").glob("chunk_*.npz"))
    assert len(kept) >= 2 and (out / LOCK_NAME).read_text() == ""  # lock released
    done = subprocess.run(argv + ["--resume"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    info = json.loads((out / "summary.json").read_text())["run_info"]["timings"]
    assert info["chunks_loaded"] == len(kept) and info["chunks_run"] == 8 - len(kept)


class _KeyValueStore:
    """The two calls of the coordination client the watchdog makes, in memory."""

    def __init__(self):
        self.data = {}

    def key_value_set(self, key, value, allow_overwrite=False):
        self.data[key] = value

    def key_value_try_get(self, key):
        return self.data[key]  # a KeyError, as the client's NOT_FOUND, if not written


@pytest.mark.parametrize("case", ["stops beating", "ended with an error", "done"])
def test_watchdog_verdicts(monkeypatch, capfd, case):
    """Process 0 of 3 watches 1 and 2 (heartbeats in a fake store, timeout 0.3 s): a process
    whose counter stops is lost, one that marked "failed" at once, and one that marked "done"
    ended normally and is not watched; exactly one message, then the exit."""
    from jaxvs.studies import watchdog

    exits = []
    monkeypatch.setattr(watchdog.os, "_exit", exits.append)
    monkeypatch.setattr(watchdog, "_client_is", lambda client: True)
    monkeypatch.setattr(watchdog, "_OUT", [None])  # no study folder named
    kv = _KeyValueStore()
    w = watchdog.Watchdog(kv, 0, 3, timeout=0.3, period=0.02)
    stop = []

    def peers():  # process 2 beats throughout; process 1 as the case says
        k = 0
        while not stop:
            k += 1
            kv.key_value_set("jaxvs/heartbeat/2", str(k))
            if case != "stops beating" or k < 10:
                kv.key_value_set("jaxvs/heartbeat/1", {"ended with an error": "failed",
                                                       "done": "done"}.get(case, str(k)))
            time.sleep(0.02)

    beat = threading.Thread(target=peers, daemon=True)
    beat.start()
    w.thread.start()
    t0 = time.monotonic()
    while not exits and time.monotonic() - t0 < (3.0 if case == "done" else 30.0):
        time.sleep(0.05)
    w.stopped.set()
    stop.append(True)
    err = capfd.readouterr().err
    if case == "done":
        assert exits == [] and "error" not in err
        return
    why = ("no heartbeat for 0.3 s: it crashed, was killed, or its host or network failed"
           if case == "stops beating" else "it ended with an error: see its output")
    assert exits == [watchdog.EXIT_LOST]
    assert err.strip().splitlines() == [
        f"error: process 1 of 3 is lost ({why}); process 0 stops too. The finished chunks of a "
        f"study are kept in its output folder: start every process again with --resume to "
        f"continue"]


@pytest.mark.slow
def test_a_start_whose_peer_never_comes_gives_up_with_one_message(tmp_path):
    """Two processes are asked for, one is started: process 0 alone (its timeout from
    --distributed-timeout) and, on another port, process 1 alone (no coordinator; its timeout
    from JAXVS_DISTRIBUTED_TIMEOUT). Each says what it waits for, then gives up after its 3 s
    with one message, exit 1 (before: silence, then jaxlib's fatal error after 300 s, exit
    134)."""
    from jaxvs.studies import watchdog

    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    ports = [_free_port(), _free_port()]
    argv = [sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), *MC, *COMMON, "--out",
            str(tmp_path / "mc"), "--distributed", "--num-processes", "2"]
    t0 = time.monotonic()
    procs = [subprocess.Popen(
        argv + ["--coordinator", f"127.0.0.1:{ports[i]}", "--process-id", str(i)]
        + (["--distributed-timeout", "3"] if i == 0 else []),
        cwd=ROOT, env=env if i == 0 else dict(env, JAXVS_DISTRIBUTED_TIMEOUT="3"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        for i in range(2)]
    outs = wait_all(procs, 120, what="the processes left alone")
    assert time.monotonic() - t0 < 60
    for i, (p, text) in enumerate(zip(procs, outs)):
        where = f"the coordinator 127.0.0.1:{ports[i]}"
        assert p.returncode == watchdog.EXIT_LOST, text[-3000:]
        assert text.strip().splitlines()[-2:] == [
            f"jaxvs: process {i} of 2: waiting for all 2 processes to connect to {where} "
            f"(process 0 runs it); giving up after 3 s (--distributed-timeout, "
            f"JAXVS_DISTRIBUTED_TIMEOUT)",
            f"error: process {i} of 2: not every process connected to {where} within 3 s "
            f"(--distributed-timeout, JAXVS_DISTRIBUTED_TIMEOUT); start every process, "
            f"--process-id 0 to 1, with the same --coordinator and --num-processes, or give a "
            f"longer timeout"], text[-3000:]
        assert "Terminating process" not in text and "Traceback" not in text
    assert not (tmp_path / "mc").exists()  # nothing written


def test_a_bad_start_timeout_is_named(monkeypatch, capsys):
    from jaxvs import studies
    from jaxvs.cli import args as cli

    for bad in (0, -1.0, float("nan"), True, "3"):
        with pytest.raises(studies.StudyError, match=r"^timeout \(of the jax\.distributed "
                                                     r"start\) must be a number of seconds > "
                                                     r"0, got "):
            studies.init_distributed(timeout=bad, coordinator_address="127.0.0.1:1",
                                     num_processes=2, process_id=0)
    monkeypatch.setenv("JAXVS_DISTRIBUTED_TIMEOUT", "soon")
    with pytest.raises(studies.StudyError, match=r"^the environment variable "
                                                 r"JAXVS_DISTRIBUTED_TIMEOUT \(of the "
                                                 r"jax\.distributed start\) must be a number "
                                                 r"of seconds > 0, got 'soon'$"):
        studies.init_distributed(coordinator_address="127.0.0.1:1", num_processes=2,
                                 process_id=0)
    p = cli.parser("monte_carlo.py", "doc", out="results/x")
    with pytest.raises(SystemExit) as exc:
        cli.parse(p, ["--distributed", "--distributed-timeout", "0"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "monte_carlo.py: error: argument --distributed-timeout: must be a number > 0, got '0'")
