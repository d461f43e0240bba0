"""Studies on a Dask cluster (jaxvs.studies.executor): a real ``LocalCluster`` of two worker
processes, one killed while the study runs, the study bitwise equal to one process (metrics
and chunk files); the bad inputs of the cluster (an unreachable scheduler, workers without
jaxvs or with another jaxvs, jax or jaxlib, a scheduler with no worker left) and of other
executors.

One cluster for the module (its workers import jax and compile once each; the session's
compilation cache, tests/conftest.py, is theirs too) and one scenario structure (0.1 s runs,
chunks of 8), so that every study here runs the one compiled program.
"""

import concurrent.futures as cf
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
import types

import cloudpickle
import numpy as np
import pytest
from distributed import Client, LocalCluster

import jaxvs
from jaxvs import studies
from jaxvs.cli import args as cli
from jaxvs.studies import executor as executors
from jaxvs.studies.uncertainty import Normal, Uniform, UncertaintyModel

# The helpers below (a build function that logs and waits) run on the workers, which cannot
# import this test module: send them by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

DURATION = 0.1
N, CHUNK = 24, 8
SEED = 4


def base():
    return jaxvs.paper_scenario(duration=DURATION)


def model():
    return UncertaintyModel({"plant.m1": Uniform(20), "plant.payload": Uniform(low=0.0, high=1.0),
                             "theta_hat0": Uniform(30), "q0": Normal(np.radians(2.0)),
                             "camera.scale": Uniform(5)}, start_margin=0.005)


def study():
    return studies.MonteCarlo(base(), model(), SEED)


def run(build, out_dir, **kw):
    mc = study()
    return studies.run_study(build, N, chunk=CHUNK, config=mc.config(), out_dir=out_dir,
                             noise_seed=SEED + 1, noisy=mc.noisy, progress=False, **kw)


@pytest.fixture(scope="module")
def cluster():
    c = LocalCluster(n_workers=2, processes=True, threads_per_worker=1, memory_limit="3GiB",
                     silence_logs=logging.CRITICAL, dashboard_address=":0")
    client = Client(c)
    yield c, client
    client.close()
    c.close()


@pytest.fixture(scope="module")
def one(tmp_path_factory):
    """The reference: the study in one process (this one), its folder."""
    out = tmp_path_factory.mktemp("one") / "study"
    return run(study().build, out), out


def chunk_files(out):
    """Every chunk file's arrays (bytes and dtype), by name."""
    files = {}
    for p in sorted((out / "chunks").iterdir()):
        with np.load(p) as z:
            files[p.name] = {k: (z[k].dtype.str, z[k].tobytes()) for k in z.files}
    return files


def same_bits(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k


class LoggedBuild:
    """The study's build, logging each chunk it builds (``chunk pid``) to ``log`` and waiting
    ``delay`` s in every chunk but the first (so that a chunk is in flight when the test kills
    its worker)."""

    def __init__(self, log, delay):
        self.log, self.delay, self.mc = str(log), delay, study()

    def __call__(self, idx):
        c = int(idx[0]) // CHUNK
        with open(self.log, "a") as fh:
            fh.write(f"{c} {os.getpid()}\n")
        if c:
            time.sleep(self.delay)
        return self.mc.build(idx)


@pytest.mark.slow
def test_a_killed_worker_costs_one_chunk_and_the_study_is_bitwise_one_process(
        cluster, one, tmp_path):
    _, client = cluster
    ref, ref_out = one
    pids = client.run(os.getpid)
    log = tmp_path / "builds.log"
    out = tmp_path / "study"
    got, error = {}, []

    def go():
        try:
            got["res"] = run(LoggedBuild(log, 4.0), out, executor=client)
        except BaseException as exc:  # noqa: BLE001 (reported by the test)
            error.append(exc)

    t = threading.Thread(target=go)
    t.start()
    killed = None
    deadline = time.monotonic() + 600
    while killed is None and t.is_alive() and time.monotonic() < deadline:
        if (out / "chunks").is_dir() and any((out / "chunks").glob("chunk_*.npz")):
            busy = [w for w, keys in client.processing().items() if keys and w in pids]
            assert busy, "no worker was running a chunk when the first one came back"
            written = {int(p.name[6:12]) for p in (out / "chunks").glob("chunk_*.npz")}
            killed = pids[busy[0]]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    t.join(600)
    assert not error, error
    assert killed is not None
    res = got["res"]
    assert res.complete and res.timings["executor"] == "dask"
    same_bits(res.metrics, ref.metrics)
    assert chunk_files(out) == chunk_files(ref_out)
    assert (out / "study_config.json").read_text() == (ref_out / "study_config.json").read_text()
    builds = [tuple(map(int, line.split())) for line in log.read_text().split("\n") if line]
    builds = [(c, pid) for c, pid in builds if pid != os.getpid()]  # the driver checks chunk 0
    lost = {c for c, pid in builds if pid == killed} - written
    n_chunks = -(-N // CHUNK)
    # the chunk in flight on the killed worker ran again on another worker, and nothing else
    # ran twice: one recompute
    assert lost and all(any(c2 == c and p != killed for c2, p in builds) for c in lost)
    assert len(builds) == n_chunks + len(lost)
    assert sorted({c for c, _ in builds}) == list(range(n_chunks))


@pytest.mark.slow
def test_an_address_and_other_executors_give_the_bits_of_one_process(cluster, one, tmp_path):
    c, _ = cluster
    ref, ref_out = one
    try:
        res = run(study().build, tmp_path / "addr", executor=c.scheduler_address)
    finally:
        executors._CLIENTS.pop(c.scheduler_address).close()
    same_bits(res.metrics, ref.metrics)
    assert chunk_files(tmp_path / "addr") == chunk_files(ref_out)
    # any object with submit: a thread pool in this process (compiled here already)
    with cf.ThreadPoolExecutor(2) as pool:
        res = run(study().build, tmp_path / "threads", executor=pool)
    assert res.timings["executor"] == "executor"
    same_bits(res.metrics, ref.metrics)
    assert chunk_files(tmp_path / "threads") == chunk_files(ref_out)


@pytest.mark.slow
def test_a_resume_on_the_cluster_completes_a_one_process_study(cluster, one, tmp_path):
    _, client = cluster
    ref, ref_out = one
    out = tmp_path / "study"
    first = run(study().build, out, max_chunks=1)
    assert not first.complete
    res = run(study().build, out, resume=True, executor=client)
    assert res.chunks_loaded == 1 and res.chunks_run == 2
    same_bits(res.metrics, ref.metrics)
    assert chunk_files(out) == chunk_files(ref_out)


def kept_copy(ref_out, tmp_path):
    """A copy of the reference folder with only its first chunk: a study to resume."""
    out = tmp_path / "study"
    shutil.copytree(ref_out, out)
    for p in sorted((out / "chunks").iterdir())[1:]:
        p.unlink()
    return out, chunk_files(out)


@pytest.mark.slow
def test_an_unreachable_scheduler_is_named_and_the_chunks_are_kept(one, tmp_path,
                                                                    monkeypatch):
    _, ref_out = one
    out, before = kept_copy(ref_out, tmp_path)
    monkeypatch.setenv("JAXVS_SCHEDULER_TIMEOUT", "1")
    with pytest.raises(studies.StudyError, match=r"cannot reach the Dask scheduler at "
                       r"'tcp://127\.0\.0\.1:9' within 1 s .*JAXVS_SCHEDULER_TIMEOUT"):
        run(study().build, out, resume=True, executor="tcp://127.0.0.1:9")
    assert chunk_files(out) == before
    monkeypatch.setenv("JAXVS_SCHEDULER_TIMEOUT", "soon")
    with pytest.raises(studies.StudyError, match="JAXVS_SCHEDULER_TIMEOUT must be a number"):
        run(study().build, out, resume=True, executor="tcp://127.0.0.1:9")


# Run on every worker by client.run (exec of the text: nothing of this module is needed
# there): jaxvs made unimportable, or its version, source or jaxlib changed, and undone.
HIDE = """
import sys
class NoJaxvs:
    def find_spec(self, name, path=None, target=None):
        if name == "jaxvs" or name.startswith("jaxvs."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys._jaxvs_saved = {k: sys.modules.pop(k) for k in list(sys.modules)
                    if k == "jaxvs" or k.startswith("jaxvs.")}
sys.meta_path.insert(0, NoJaxvs())
"""
UNHIDE = """
import sys
sys.meta_path[:] = [f for f in sys.meta_path if type(f).__name__ != "NoJaxvs"]
sys.modules.update(sys.__dict__.pop("_jaxvs_saved"))
"""
PATCH = """
import jaxvs, jaxvs._io as io, jaxvs._version as v
io._test_saved = (v.__version__, io._own_fingerprint, io._version)
if WHAT == "version":
    v.__version__ = "0.0.9"
elif WHAT == "source":
    io._own_fingerprint = lambda: "ab" * 32
else:
    io._version = lambda name, real=io._version: "0.0.1" if name == "jaxlib" else real(name)
"""
UNPATCH = """
import jaxvs, jaxvs._io as io, jaxvs._version as v
v.__version__, io._own_fingerprint, io._version = io.__dict__.pop("_test_saved")
"""


def on_workers(client, text, **names):
    client.run(exec, text, {"__name__": "jaxvs_test_patch", **names})


@pytest.mark.slow
def test_workers_without_jaxvs_are_refused_before_any_chunk(cluster, one, tmp_path):
    _, client = cluster
    _, ref_out = one
    out, before = kept_copy(ref_out, tmp_path)
    on_workers(client, HIDE)
    try:
        with pytest.raises(studies.StudyError, match=r"the Dask worker tcp://\S+ cannot import "
                           r"jaxvs \(ModuleNotFoundError: No module named 'jaxvs\S*'\); "
                           r"install jaxvs .*; nothing was run"):
            run(study().build, out, resume=True, executor=client)
    finally:
        on_workers(client, UNHIDE)
    assert chunk_files(out) == before


@pytest.mark.parametrize("what", ["version", "source", "jaxlib"])
def test_workers_with_another_jaxvs_or_jaxlib_are_refused_naming_both(cluster, one, tmp_path,
                                                                       what):
    _, client = cluster
    _, ref_out = one
    out, before = kept_copy(ref_out, tmp_path)
    mine = executors.describe(executors.identity())
    on_workers(client, PATCH, WHAT=what)
    try:
        with pytest.raises(studies.StudyError) as err:
            run(study().build, out, resume=True, executor=client)
    finally:
        on_workers(client, UNPATCH)
    msg = str(err.value)
    theirs = {"version": "jaxvs 0.0.9 (source", "source": "(source abababababab)",
              "jaxlib": "jaxlib 0.0.1 on"}[what]
    assert msg.startswith("the Dask worker tcp://") and theirs in msg, msg
    assert f"this process {mine}" in msg and msg.endswith("nothing was run"), msg
    assert chunk_files(out) == before


def test_a_late_worker_with_other_code_refuses_its_chunk(one):
    """A worker that joined after the check: the task itself compares (no cluster)."""
    mc = study()
    other = {**executors.identity(), "jax": "0.0.1"}
    task = executors.ChunkTask(build=mc.build, n_runs=N, chunk=CHUNK, noisy=False,
                               noise_seed=None, noise_index=None, why="", x64=True,
                               expect=other)
    with pytest.raises(studies.StudyError, match=r"the worker process \d+ on \S+ runs jaxvs "
                       r".*, jax [^,]+, jaxlib .*, this process .*jax 0\.0\.1, .*install the "
                       r"same jaxvs"):
        executors.run_chunk(task, 0)


def test_a_scheduler_with_no_worker_left_stops_the_study(one, tmp_path, monkeypatch):
    _, ref_out = one
    out, before = kept_copy(ref_out, tmp_path)
    monkeypatch.setenv("JAXVS_WORKER_TIMEOUT", "1")
    with LocalCluster(n_workers=0, processes=False, dashboard_address=":0",
                      silence_logs=logging.CRITICAL) as empty, Client(empty) as client:
        with pytest.raises(studies.StudyError, match=r"the Dask scheduler at \S+ has had no "
                           r"worker for 1 s \(2 chunks still to run; every worker died or "
                           r"left\).*JAXVS_WORKER_TIMEOUT.*the finished chunks are kept in "
                           r".*rerun with --resume"):
            run(study().build, out, resume=True, executor=client)
    assert chunk_files(out) == before


def test_a_chunk_lost_with_every_worker_that_ran_it_is_named():
    from distributed.scheduler import KilledWorker

    pool = object.__new__(executors._Dask)
    pool.out_dir, pool.address = "results/mc", "tcp://h:8786"
    exc = KilledWorker("jaxvs-chunk-000002", types.SimpleNamespace(address="tcp://h:4000"), 3)
    why = pool.explain(exc, 2, "16-23")
    assert isinstance(why, studies.StudyError)
    assert str(why).startswith("chunk 2 (runs 16-23) was lost with its Dask worker more often "
                               "than distributed.scheduler.allowed-failures (3) allows")
    assert str(why).endswith("kept in results/mc: rerun with --resume (resume=True)")
    assert pool.explain(ValueError("a chunk's own error"), 2, "16-23") is None


class Raises:
    """A build whose second chunk raises (a bad sample, named), once the first chunk's file is
    written (the workers share this machine's folders)."""

    def __init__(self, out):
        self.mc, self.out = study(), str(out)

    def __call__(self, idx):
        if int(idx[0]) // CHUNK == 1:
            first = os.path.join(self.out, "chunks", "chunk_000000.npz")
            end = time.monotonic() + 300
            while not os.path.exists(first) and time.monotonic() < end:
                time.sleep(0.05)
            raise jaxvs.ScenarioError(f"run {int(idx[0])}: plant.m1 must be > 0")
        return self.mc.build(idx)


@pytest.mark.slow
def test_a_chunk_that_raises_stops_the_study_with_its_error_and_keeps_the_others(
        cluster, one, tmp_path):
    _, client = cluster
    _, ref_out = one
    out = tmp_path / "study"
    with pytest.raises(jaxvs.ScenarioError, match=r"^run 8: plant\.m1 must be > 0$"):
        run(Raises(out), out, executor=client)
    ref = chunk_files(ref_out)
    got = chunk_files(out)
    assert "chunk_000000.npz" in got and "chunk_000001.npz" not in got
    assert all(got[k] == ref[k] for k in got)
    cfg = json.loads((out / "study_config.json").read_text())
    assert cfg == json.loads((ref_out / "study_config.json").read_text())


def test_a_bad_executor_and_distributed_are_refused(capsys, monkeypatch):
    with pytest.raises(studies.StudyError, match="executor must be a dask.distributed.Client, "
                       "the address of a Dask scheduler"):
        run(study().build, None, executor=42)
    import jax

    with monkeypatch.context() as m:
        m.setattr(jax, "process_count", lambda: 2)
        with pytest.raises(studies.StudyError, match=r"^executor= \(chunks as the tasks of a "
                           r"Dask cluster or another executor\) and jax.distributed \(2 "
                           r"processes\) exclude each other: give one of them$"):
            run(study().build, None, executor="tcp://h:1")
    p = cli.parser("x.py", "Doc.", out="o")
    with pytest.raises(SystemExit) as exit_:
        cli.parse(p, ["--scheduler", "tcp://h:8786", "--distributed"])
    assert exit_.value.code == 2
    assert ("error: --scheduler and --distributed exclude each other"
            in capsys.readouterr().err)
    a = cli.parse(p, ["--scheduler", "tcp://h:8786"])
    assert cli.study_options(a)["executor"] == "tcp://h:8786"


@pytest.mark.slow
def test_the_scripts_name_an_unreachable_scheduler_before_anything_runs(tmp_path, monkeypatch,
                                                                      capsys):
    from helpers import run_script, set_tripwire

    set_tripwire(monkeypatch)
    monkeypatch.setenv("JAXVS_SCHEDULER_TIMEOUT", "1")
    for script in ("monte_carlo", "gain_grid"):
        out = tmp_path / script
        assert run_script(script, ["--host-devices", "1", "--duration", "0.1", "--out", out,
                                   "--no-progress", "--scheduler", "tcp://127.0.0.1:9"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: cannot reach the Dask scheduler at "
                                  "'tcp://127.0.0.1:9' within 1 s ("), err
        assert not (out / "chunks").exists() and not (out / "study_config.json").exists()


def test_without_dask_an_address_names_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    with pytest.raises(studies.StudyError, match=r"a scheduler address \('tcp://h:1'\) needs "
                       r"dask.distributed, which is not installed: pip install -e "
                       r"'.\[cluster\]'"):
        executors.connect("tcp://h:1")
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "distributed" else real(name, *a))
    with pytest.raises(SystemExit):
        cli.parse(cli.parser("x.py", "Doc.", out="o"), ["--scheduler", "tcp://h:1"])
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "x.py: error: argument --scheduler: needs dask.distributed, which is not installed: "
        "pip install -e '.[cluster]'")


def test_a_broken_process_pool_is_named():
    from concurrent.futures.process import BrokenProcessPool

    pool = executors._Futures(None, {}, "results/mc")
    why = pool.explain(BrokenProcessPool("a child process terminated"), 1, "8-15")
    assert str(why).startswith("a worker process of the executor died while the study ran "
                               "(chunk 1, runs 8-15; BrokenProcessPool: a child process")
    assert str(why).endswith("kept in results/mc: rerun with --resume (resume=True)")


@pytest.mark.slow
def test_monte_carlo_py_with_scheduler_writes_what_one_process_writes(cluster, tmp_path):
    from helpers import run_script

    c, _ = cluster
    argv = ["--host-devices", "1", "--duration", "0.1", "--runs", "16", "--chunk", "8",
            "--check-step", "0", "--worst", "0", "--no-plots", "--no-progress"]
    assert run_script("monte_carlo", [*argv, "--out", tmp_path / "one"]) == 0
    try:
        assert run_script("monte_carlo", [*argv, "--out", tmp_path / "dask",
                                          "--scheduler", c.scheduler_address]) == 0
    finally:
        executors._CLIENTS.pop(c.scheduler_address).close()
    for name in ("runs.csv", "percentiles.csv", "study_config.json"):
        assert (tmp_path / "dask" / name).read_text() == (tmp_path / "one" / name).read_text()
    one, dask = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("one", "dask"))
    assert dask.pop("run_info")["timings"]["executor"] == "dask"
    one.pop("run_info")
    assert dask == one
    assert chunk_files(tmp_path / "dask") == chunk_files(tmp_path / "one")
