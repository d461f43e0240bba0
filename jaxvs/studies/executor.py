"""Chunks as the tasks of an executor: a Dask cluster (``dask.distributed``, its
``dask-jobqueue`` on SLURM/PBS) or any object with ``submit``, through one seam.

A chunk is a pure function of the study and its index: :class:`ChunkTask` ``(c)`` builds,
validates and simulates chunk ``c`` on the devices of the process it runs in, exactly as one
process does (:mod:`jaxvs.studies.programs`: the same padding to :data:`LANE`, the same
compiled program, compiled once per worker process and kept in its cache by batch signature),
and returns its metrics. The driver (the process that called
:func:`~jaxvs.studies.run_study`) submits every chunk still to run, writes each chunk file as
its result comes back (atomic, checksummed, in its locked folder: the workers write nothing)
and shows the progress bar. So the results are bitwise those of one process on the same
platform and jaxlib, whatever the number of workers and whichever of them ran (or lost) a
chunk.

What ``executor=`` may be:

- a ``dask.distributed.Client``; or the address of a Dask scheduler (``"tcp://host:8786"``),
  for which jaxvs makes a client (one per address and process, kept for the next study) and
  gives up after ``JAXVS_SCHEDULER_TIMEOUT`` seconds (default
  :data:`CONNECT_TIMEOUT_S`) when the scheduler cannot be reached. Before any chunk runs,
  every worker is asked (``client.run``) for its jaxvs version and source fingerprint, jax,
  jaxlib and platform; a worker without jaxvs or with other ones is refused, naming both
  (its runs would not be bitwise this jaxvs's). A task lost with its worker is run again on
  another by the scheduler (Dask counts it as suspicious; past
  ``distributed.scheduler.allowed-failures``, default 3, it raises ``KilledWorker``, which
  stops the study with a message naming the chunk). Tasks are submitted with ``retries=0``:
  a chunk that raises raises the same error again (it is a pure function), so the study stops
  at once with the chunk's error. When the scheduler has had no worker for
  ``JAXVS_WORKER_TIMEOUT`` seconds (default :data:`WORKER_TIMEOUT_S`) the study stops with
  one message. In every case the chunks that came back are kept in ``out_dir``.
- any other object whose ``submit(fn, *args)`` returns a future with ``result()`` (the
  value, or the task's exception raised), ``done()`` and ``cancel()``: a
  ``concurrent.futures.ProcessPoolExecutor`` (``mp_context=multiprocessing.get_context(
  "spawn")``: a forked JAX process can hang), a Ray adapter (the guide). ``fn`` and its
  arguments must be sent to the worker by the executor (a process pool pickles them; the
  build function of a study is then a module-level function or a method of a
  :class:`~jaxvs.studies.MonteCarlo` or :class:`~jaxvs.studies.GainGrid`). The workers are
  not asked beforehand; each task checks its worker's jaxvs, jax, jaxlib and platform
  against the driver's and raises :class:`~jaxvs.errors.StudyError` naming both.

Nothing here imports Dask until an executor is given; ``pip install -e '.[cluster]'``
brings it.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import os
import socket
import time
import uuid

import jax
import numpy as np

from ..errors import StudyError
from ..sim.batch import pad, validate_batch
from ..sim.rollout import METRIC_NAMES
from .programs import check_noise, launch, local_metrics, noise_keys, per_device_batch, result

CONNECT_TIMEOUT_S = 10.0  # s: a scheduler address that cannot be reached within it is refused
CONNECT_TIMEOUT_ENV = "JAXVS_SCHEDULER_TIMEOUT"
WORKER_TIMEOUT_S = 300.0  # s: a scheduler with no worker for this long stops the study
WORKER_TIMEOUT_ENV = "JAXVS_WORKER_TIMEOUT"
POLL_S = 1.0  # s between the driver's checks of the workers while no result comes

_CLIENTS = {}  # {address: the client jaxvs made for it}, one per process


def _seconds(env, default):
    text = os.environ.get(env)
    if text is None or text == "":
        return default
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not v > 0 or v == float("inf"):
        raise StudyError(f"the environment variable {env} must be a number of seconds > 0, "
                         f"got {text!r}")
    return v


# --- what a worker runs ----------------------------------------------------------------------

def identity() -> dict:
    """What a study's bits depend on in a process: ``{"code": jaxvs version and source
    fingerprint (:func:`jaxvs._io.code_identity`), "jax": version, "numerics": platform,
    device kind, jaxlib, lane (:func:`~jaxvs.studies.numerics`)}``."""
    from .._io import code_identity
    from .programs import numerics

    return {"code": code_identity(), "jax": jax.__version__, "numerics": numerics()}


def describe(ident) -> str:
    """``jaxvs 0.1.0 (source 1a2b3c4d5e6f), jax 0.8.1, jaxlib 0.8.1 on cpu (cpu)``."""
    from .._io import describe_code

    n = ident.get("numerics") or {}
    return (f"{describe_code(ident.get('code'))}, jax {ident.get('jax', '?')}, jaxlib "
            f"{n.get('jaxlib', '?')} on {n.get('platform', '?')} ({n.get('device_kind', '?')})")


def _refusal(where, got, expect):
    return (f"{where} runs {describe(got)}, this process {describe(expect)}: its runs would "
            f"not be bitwise this jaxvs's (a study's runs come from one code, jax and jaxlib "
            f"on one platform); install the same jaxvs (same source), jax and jaxlib on every "
            f"worker (pip install -e '.[cluster]' from this checkout)")


def _this_worker():
    try:
        from distributed import get_worker

        return f"the Dask worker {get_worker().address}"
    except Exception:  # noqa: BLE001 (not in a Dask worker)
        return f"the worker process {os.getpid()} on {socket.gethostname()}"


@dataclasses.dataclass(frozen=True)
class ChunkTask:
    """Chunk ``c`` of a study, as a task: ``task(c)`` builds, validates and simulates it in
    the process it runs in (a worker) and returns ``{"chunk", "metrics", "validate_s",
    "compile_s", "simulated", "per_device_batch", "devices", "worker"}``. Picklable (Dask
    pickles with cloudpickle) when ``build`` is. ``expect``: the driver's :func:`identity`,
    checked against the worker's first; ``x64``: the driver's ``jax_enable_x64``."""

    build: object
    n_runs: int
    chunk: int
    noisy: bool
    noise_seed: int | None
    noise_index: np.ndarray | None
    why: str
    x64: bool
    expect: dict

    def __call__(self, c):
        return run_chunk(self, c)


def run_chunk(task: ChunkTask, c: int) -> dict:
    """What a worker does for chunk ``c`` of ``task`` (:class:`ChunkTask`)."""
    mine = identity()
    if mine != task.expect:
        raise StudyError(_refusal(_this_worker(), mine, task.expect))
    if bool(jax.config.jax_enable_x64) != task.x64:  # the driver's precision
        jax.config.update("jax_enable_x64", task.x64)
    t0 = time.perf_counter()
    idx = np.arange(c * task.chunk, min((c + 1) * task.chunk, task.n_runs))
    batch = validate_batch(task.build(idx), idx)
    check_noise(batch, idx, task.noisy, task.why)
    t_validate = time.perf_counter() - t0
    devices = sorted(jax.local_devices(), key=lambda d: d.id)
    local = list(enumerate(devices))
    per = per_device_batch(idx.size, len(devices))
    size = per * len(devices)
    keys = (noise_keys(idx, size, task.noise_seed, task.noise_index) if task.noisy
            else None)
    launched, t_c, n_sim = launch(pad(batch, size), idx.size, local, len(devices), keys)
    del batch
    res = result(local_metrics(launched, local), idx.size, launched)
    return {"chunk": int(c), "metrics": res, "validate_s": t_validate, "compile_s": t_c,
            "simulated": int(n_sim), "per_device_batch": int(per), "devices": len(devices),
            "worker": _this_worker()}


# The probe client.run sends to every Dask worker, pickled by value (a module that is not
# importable there), so that a worker without jaxvs answers with its import error.
_PROBE = '''
def probe():
    try:
        from jaxvs.studies.executor import identity
        return {"identity": identity()}
    except BaseException as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}
'''


def _probe():
    space = {"__name__": "jaxvs_worker_probe"}
    exec(compile(_PROBE, "<jaxvs worker probe>", "exec"), space)  # noqa: S102
    return space["probe"]


# --- the driver's side -----------------------------------------------------------------------

class _Futures:
    """Any executor whose ``submit`` returns futures (``concurrent.futures`` or alike)."""

    kind = "executor"

    def __init__(self, executor, expect, out_dir):
        self.executor, self.expect, self.out_dir = executor, expect, out_dir

    def submit(self, task, c):
        return self.executor.submit(task, c)

    def wait(self, futures, timeout):
        if all(isinstance(f, cf.Future) for f in futures):
            return list(cf.wait(futures, timeout, cf.FIRST_COMPLETED).done)
        end = time.monotonic() + timeout
        while True:
            done = [f for f in futures if f.done()]
            if done or time.monotonic() >= end:
                return done
            time.sleep(0.02)

    def n_workers(self):
        return None  # unknown

    def release(self, future):
        pass

    def cancel(self, futures):
        for f in futures:
            f.cancel()

    def explain(self, exc, c, runs):
        if type(exc).__name__ == "BrokenProcessPool":
            return StudyError(f"a worker process of the executor died while the study ran "
                              f"(chunk {c}, runs {runs}; {type(exc).__name__}: {exc}); the "
                              f"study stops{kept(self.out_dir)}")
        return None

    def where(self):
        return type(self.executor).__name__


class _Dask(_Futures):
    """A ``dask.distributed.Client``."""

    kind = "dask"

    def __init__(self, client, expect, out_dir, address=None):
        super().__init__(client, expect, out_dir)
        self.address = address or getattr(getattr(client, "scheduler", None), "address",
                                           None) or "?"
        self.token = uuid.uuid4().hex[:8]
        self.check_workers()

    def check_workers(self):
        """Ask every worker for its :func:`identity`; refuse the first that differs."""
        try:
            answers = self.executor.run(_probe())
        except Exception as exc:  # noqa: BLE001
            raise StudyError(f"could not ask the workers of the Dask scheduler at "
                             f"{self.address} for their jaxvs ({type(exc).__name__}: {exc}); "
                             f"nothing was run") from exc
        bad = []
        for worker, ans in sorted(answers.items()):
            if "error" in ans:
                bad.append(f"the Dask worker {worker} cannot import jaxvs ({ans['error']}); "
                           f"install {describe(self.expect)} on every worker (pip install -e "
                           f"'.[cluster]' from this checkout)")
            elif ans["identity"] != self.expect:
                bad.append(_refusal(f"the Dask worker {worker}", ans["identity"], self.expect))
        if bad:
            more = f" (and {len(bad) - 1} more workers)" if len(bad) > 1 else ""
            raise StudyError(f"{bad[0]}{more}; nothing was run")

    def submit(self, task, c):
        # retries=0: a chunk's exception is its own (a pure function raises it again); a
        # task lost with its worker is rescheduled by the scheduler without counting retries
        return self.executor.submit(task, c, key=f"jaxvs-chunk-{c:06d}-{self.token}",
                                    pure=False, retries=0)

    def wait(self, futures, timeout):
        from distributed import wait

        try:
            return list(wait(futures, timeout=timeout, return_when="FIRST_COMPLETED").done)
        except TimeoutError:
            return []

    def release(self, future):
        future.release()

    def n_workers(self):
        try:
            return len(self.executor.nthreads())
        except Exception:  # noqa: BLE001 (the scheduler is unreachable: the futures say so)
            return None

    def cancel(self, futures):
        if futures:
            try:
                self.executor.cancel(futures)
            except Exception:  # noqa: BLE001 (the client is closing or lost)
                pass

    def explain(self, exc, c, runs):
        name = type(exc).__name__
        if name == "KilledWorker":
            n = getattr(exc, "allowed_failures", None)
            if not isinstance(n, int):
                import dask

                n = dask.config.get("distributed.scheduler.allowed-failures")
            return StudyError(f"chunk {c} (runs {runs}) was lost with its Dask worker more "
                              f"often than distributed.scheduler.allowed-failures ({n}) "
                              f"allows ({name}: {exc}): every worker that ran it died (out of "
                              f"memory? raise the workers' memory limit or lower --chunk; "
                              f"the worker logs say); the study stops{kept(self.out_dir)}")
        if isinstance(exc, (cf.CancelledError,)) or name in ("FutureCancelledError",
                                                              "CancelledError"):
            return StudyError(f"the task of chunk {c} (runs {runs}) was cancelled by the Dask "
                              f"scheduler at {self.address} (it was restarted or the "
                              f"connection to it was lost: {name}: {exc}); the study "
                              f"stops{kept(self.out_dir)}")
        return None

    def where(self):
        return f"the Dask scheduler at {self.address}"


def kept(out_dir):
    if out_dir is None:
        return " (no out_dir: nothing was kept)"
    return f"; the finished chunks are kept in {out_dir}: rerun with --resume (resume=True)"


def connect(address, timeout=None):
    """A ``dask.distributed.Client`` of the scheduler at ``address`` (one per address and
    process, kept for the next study); refused with :class:`~jaxvs.errors.StudyError` when
    dask.distributed is not installed or the scheduler cannot be reached within ``timeout``
    seconds (default: the environment variable ``JAXVS_SCHEDULER_TIMEOUT``, else
    :data:`CONNECT_TIMEOUT_S`)."""
    timeout = _seconds(CONNECT_TIMEOUT_ENV, CONNECT_TIMEOUT_S) if timeout is None else timeout
    try:
        import distributed
    except ImportError:
        raise StudyError(f"a scheduler address ({address!r}) needs dask.distributed, which is "
                         f"not installed: pip install -e '.[cluster]'") from None
    client = _CLIENTS.get(address)
    if client is not None and client.status == "running":
        return client
    try:
        client = distributed.Client(address, timeout=timeout, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 (OSError, TimeoutError, ValueError of a bad address)
        text = str(exc) or type(exc).__name__
        raise StudyError(f"cannot reach the Dask scheduler at {address!r} within {timeout:g} s "
                         f"({type(exc).__name__}: {text}); start it (dask scheduler; dask "
                         f"worker ADDRESS on each machine) or give its address as "
                         f"tcp://HOST:PORT; the connect timeout is the environment variable "
                         f"{CONNECT_TIMEOUT_ENV} (s); nothing was run") from None
    _CLIENTS[address] = client
    return client


def pool(executor, expect, out_dir):
    """The driver's handle on ``executor`` (a Dask client, a scheduler address, or an object
    with ``submit``), connected, its workers checked."""
    if isinstance(executor, str):
        return _Dask(connect(executor), expect, out_dir, address=executor)
    if type(executor).__module__.split(".")[0] == "distributed" and hasattr(executor, "run"):
        return _Dask(executor, expect, out_dir)
    if callable(getattr(executor, "submit", None)):
        return _Futures(executor, expect, out_dir)
    raise StudyError(f"executor must be a dask.distributed.Client, the address of a Dask "
                     f"scheduler (tcp://HOST:PORT) or an object whose submit(fn, *args) "
                     f"returns futures (concurrent.futures.ProcessPoolExecutor), got "
                     f"{type(executor).__name__} {executor!r:.80}")


def _check_result(out, c, n):
    res = out.get("metrics") if isinstance(out, dict) else None
    want = {*METRIC_NAMES, "obstacle_r"}
    if (not isinstance(res, dict) or set(res) != want
            or any(np.shape(v) != (n,) for v in res.values())):
        raise StudyError(f"the executor returned no metrics of chunk {c} ({n} runs) but "
                         f"{type(out).__name__} {out!r:.120}: it must return what "
                         f"jaxvs.studies.executor.ChunkTask returns")
    return res


def stream(todo, opts, pool, task, store, t_validate):
    """Submit the chunks ``todo`` as tasks of ``pool``, write and store each as it comes back
    (any order); returns ``(compile s, run s, runs simulated, facts)`` (the compile seconds
    are the workers', overlapping the run)."""
    t0 = time.perf_counter()
    bar = opts.bar()
    futures = {}
    t_compile, simulated, facts, workers = 0.0, 0, {}, set()
    none_since = None
    wait_s = _seconds(WORKER_TIMEOUT_ENV, WORKER_TIMEOUT_S)
    try:
        for c in todo:
            futures[pool.submit(task, int(c))] = int(c)
        while futures:
            done = pool.wait(list(futures), POLL_S)
            got = bool(done)
            while done:
                f = done.pop()
                c = futures.pop(f)
                idx = opts.runs_of(c)
                runs = f"{idx[0]}-{idx[-1]}"
                try:
                    out = f.result()
                except Exception as exc:
                    why = pool.explain(exc, c, runs)
                    if why is None:
                        raise
                    raise why from exc
                res = _check_result(out, c, idx.size)
                opts.write(c, idx, res)
                store(c, res)
                bar.update(idx.size)
                t_validate[0] += float(out.get("validate_s", 0.0))
                t_compile += float(out.get("compile_s", 0.0))
                simulated += int(out.get("simulated", 0))
                workers.add(out.get("worker"))
                facts.setdefault("devices", out.get("devices"))
                facts.setdefault("per_device_batch", out.get("per_device_batch"))
                # no reference left to a fetched result: a worker that dies holding it
                # does not make the scheduler compute it again
                pool.release(f)
                f = None
            if got or not futures:
                none_since = None
                continue
            n = pool.n_workers()
            if n == 0:
                none_since = time.monotonic() if none_since is None else none_since
                if time.monotonic() - none_since > wait_s:
                    raise StudyError(
                        f"{pool.where()} has had no worker for {wait_s:g} s "
                        f"({len(futures)} chunks still to run; every worker died or left): "
                        f"start workers (dask worker ADDRESS) and rerun; the wait is the "
                        f"environment variable {WORKER_TIMEOUT_ENV} (s); the study "
                        f"stops{kept(opts.out_dir)}")
            else:
                none_since = None
    finally:
        if futures:
            pool.cancel(list(futures))
        bar.close()
    facts = {"devices": facts.get("devices"), "processes": 1,
             "per_device_batch": facts.get("per_device_batch"), "executor": pool.kind,
             "workers": len(workers)}
    return t_compile, time.perf_counter() - t0, simulated, facts

