"""The study engine: runs streamed in chunks through one compiled, vmapped simulator per
device.

A study is ``n_runs`` closed loops (docs/model.md §8), each a :class:`~jaxvs.Scenario` that is
a pure function of its run index (``build(indices)``; keyed sampling,
:mod:`jaxvs.studies.uncertainty`). Runs are streamed in chunks of ``chunk`` scenarios. A chunk is
split into equal slices, one per device of ``jax.devices()``; every slice holds a multiple of
:data:`LANE` runs (the chunk is padded to ``n_devices * LANE * ceil(n / (n_devices * LANE))``
runs, no more) and is placed on its device and run by that device's compiled
``jit(vmap(simulate))``, all devices at once (:mod:`jaxvs.studies.programs`). Only the
summary :class:`~jaxvs.Metrics` of a run are kept, so memory is bounded by the chunk, not the
study. Compiled programs are cached by batch structure, shapes and device.

Determinism (docs/bad_inputs.md): every device runs the one-device program, never an SPMD
partition of it, and a run's lane in a vector of :data:`LANE` runs does not change its
rounding, so a study's metrics are bitwise the same whatever the chunk size, the device count
or the process count, on the same platform and jaxlib (checked by tests/test_studies.py and
tests/test_distributed.py). The config saved beside the chunks records the platform, device
kind and jaxlib (``numerics``) and the jaxvs version and SHA-256 of its source (``code``,
:func:`jaxvs._io.code_identity`), and a resume refuses to mix them.

Chunks are built and validated as they come up (sampling streamed with the simulation): a
study of any size starts at once and holds one chunk's scenarios at a time.

The study's folder (``out_dir``: chunk files, ``study_config.json``, resume, set-aside) is
:mod:`jaxvs.studies.chunks`'; several processes under ``jax.distributed`` (process 0 writes,
every process runs its devices' slices) :mod:`jaxvs.studies.processes`'; chunks run as the
tasks of an executor (a Dask cluster: workers that come and go, the driver writes)
:mod:`jaxvs.studies.executor`'s. This module is the orchestration: :func:`run_study` and its
streaming loop, :class:`StudyResult`, :func:`simulate_runs`.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import numpy as np
from jax.experimental import multihost_utils

from .._checks import RUNS_MAX, is_integer
from .._io import release_lock
from .._memory import ensure_room
from ..errors import StudyError, StudyWarning  # noqa: F401 (StudyWarning: imported from here)
from ..sim.batch import broadcast, pad, validate_batch
from ..sim.rollout import simulate
from ..sim.scenario import Scenario
from . import executor as executors
from . import watchdog
from .chunks import (CHUNK_NAME as _CHUNK_NAME, check_chunk, check_saved_study,  # noqa: F401
                     chunk_checksum, chunk_path, config_checksum, prepare_out_dir,
                     read_chunk, saved_config, write_chunk)
from .processes import init_distributed, on_main, slots  # noqa: F401 (public here too)
from .programs import LANE, numerics, per_device_batch  # noqa: F401 (public here too)
from .programs import programs as _programs
from .programs import check_noise, has_noise, launch, local_metrics, noise_keys, result
from .watchdog import collective


@dataclasses.dataclass
class StudyResult:
    """Per-run results of a batched study.

    ``metrics``: ``{name: (n_runs,)}`` for every :class:`~jaxvs.Metrics` field plus
    ``obstacle_r`` (m, each run's zone radius); ``complete``: all chunks done (False after
    ``max_chunks``; then ``metrics`` is ``None``); ``timings`` in s; ``config`` as saved;
    ``set_aside``: ``[{"file", "moved_to", "reason", "runs"}]`` for every chunk file that
    could not be used on resume and was computed again.
    """

    metrics: dict | None
    complete: bool
    n_runs: int
    config: dict
    timings: dict
    chunks_loaded: int = 0
    chunks_run: int = 0
    set_aside: list = dataclasses.field(default_factory=list)

    def to_xarray(self, study=None, failures=None):
        """The runs as an ``xarray.Dataset`` laid out by the study (a Monte Carlo: dimension
        ``run``, the sampled values as coordinates; a grid: one dimension per axis, and
        ``sample``); ``study`` (the study returned with this result) draws the sampled values
        again, ``failures`` (:func:`~jaxvs.studies.check_failures`) adds the failure
        classes. Needs the ``xarray`` extra: :func:`jaxvs.studies.labelled.to_xarray`."""
        from .labelled import to_xarray

        return to_xarray(self, study, failures)




@dataclasses.dataclass
class Stream:
    """What the streaming loop knows of a study: its runs and chunks, noise, folder and
    progress bar."""

    n_runs: int
    chunk: int
    noisy: bool
    noise_seed: int | None = None
    noise_index: np.ndarray | None = None
    out_dir: object = None
    config_sum: str = ""
    show: bool = False
    desc: str = "runs"
    n_done: int = 0  # runs already finished (loaded on resume), for the progress bar

    def runs_of(self, c):
        return np.arange(c * self.chunk, min((c + 1) * self.chunk, self.n_runs))

    def keys(self, idx, size):
        """The noise keys of runs ``idx`` padded to ``size`` (None without noise)."""
        if not self.noisy:
            return None
        return noise_keys(idx, size, self.noise_seed, self.noise_index)

    def write(self, c, idx, res):
        """Write chunk ``c`` (process 0 alone; a write error stops every process)."""
        if self.out_dir is None:
            return

        def write():
            write_chunk(chunk_path(self.out_dir, c), idx, res, self.config_sum)
            return None, {}

        on_main(write)

    def bar(self):
        from .._progress import bar as progress_bar

        return progress_bar(total=self.n_runs, initial=self.n_done, unit="run",
                            desc=self.desc, show=self.show, smoothing=0.05)


def _check_args(n_runs, chunk, max_chunks, resume, overwrite, noisy, noise_seed):
    check_chunk(chunk)
    if not is_integer(n_runs) or n_runs < 1:
        raise StudyError(f"n_runs must be an integer >= 1, got {n_runs!r}")
    if n_runs > RUNS_MAX:
        raise StudyError(f"n_runs must be at most {RUNS_MAX} (runs of one study), got {n_runs}")
    if max_chunks is not None and (not is_integer(max_chunks) or max_chunks < 0):
        raise StudyError(f"max_chunks must be an integer >= 0, got {max_chunks!r}")
    if resume and overwrite:
        raise StudyError("resume and overwrite exclude each other: resume continues the study "
                         "in out_dir, overwrite discards it")
    if noisy is not None and not isinstance(noisy, (bool, np.bool_)):
        raise StudyError(f"noisy must be True, False or None (decided by the first chunk), "
                         f"got {noisy!r}")
    if noise_seed is not None and (not is_integer(noise_seed) or not
                                   0 <= noise_seed < 2**32):
        raise StudyError(f"noise_seed must be an integer in [0, 2**32) or None, got "
                         f"{noise_seed!r}")


def run_study(build, n_runs, *, chunk=256, config=None, out_dir=None, resume=False,
              overwrite=False, max_chunks=None, noise_seed=None, noise_index=None,
              noisy=None, progress=True, desc="runs", executor=None) -> StudyResult:
    """Stream runs ``0 … n_runs-1`` through the vmapped simulator on every device.

    Sampling and validation are streamed with the simulation: each chunk is built and
    validated as it comes up (while the previous chunk runs), so a study of any size starts
    at once and holds one chunk's scenarios at a time. The first chunk to run, and
    ``out_dir``, are checked before anything is compiled; a bad sample in a later chunk
    raises :class:`~jaxvs.ScenarioError` naming the run and the field when its chunk comes
    up, after the chunk before it is finished (and written to ``out_dir``): the finished
    chunks are kept.

    Args:
      build: ``build(indices) -> Scenario``, the batched scenario (NumPy leaves, leading axis
        ``len(indices)``) of those runs; a pure function of the indices.
      n_runs: number of runs (>= 1).
      chunk: runs per chunk file; a chunk is one call per device, so it bounds memory.
      config: JSON-able description of the study, saved and compared on resume.
      out_dir: folder for ``study_config.json`` and ``chunks/`` (None: keep nothing); a
        folder of its own (:func:`jaxvs._io.check_out_dir`), locked while the study runs.
      resume: load the chunks finished in ``out_dir`` (same config, each file's checksums
        checked) and run the rest.
      overwrite: discard chunk files of an earlier study in ``out_dir``.
      max_chunks: stop after running this many new chunks (an interruption, for tests).
      noise_seed: run ``i`` draws pixel noise from ``fold_in(PRNGKey(noise_seed), i)``;
        needed only when a run has ``sensor.pixel_noise > 0``.
      noise_index: integers ``(n_runs,)``: run ``i`` draws its noise from
        ``fold_in(PRNGKey(noise_seed), noise_index[i])`` instead (a re-run of chosen runs of
        a study with the study's own noise: ``build(idx)`` builds study runs
        ``noise_index[idx]``).
      noisy: whether runs may draw pixel noise (the compiled program takes noise keys):
        ``True``/``False`` as the study's structure says (:attr:`MonteCarlo.noisy`,
        :attr:`GainGrid.noisy`), or None: as the first chunk (runs ``0 …``) says. A run
        with ``sensor.pixel_noise > 0`` in a study set up without noise is refused when its
        chunk comes up.
      progress: show a progress bar (process 0 only).
      desc: label of the progress bar.
      executor: run the chunks as the tasks of an executor instead of on this process's
        devices (:mod:`jaxvs.studies.executor`): a ``dask.distributed.Client``, the address
        of a Dask scheduler (``"tcp://host:8786"``: jaxvs connects, within
        ``JAXVS_SCHEDULER_TIMEOUT`` s, default 10), or any object whose ``submit(fn, *args)``
        returns a future with ``result()``, ``done()`` and ``cancel()`` (a
        ``concurrent.futures.ProcessPoolExecutor``). A worker builds, validates and simulates
        its chunk (compiled once per worker process); this process alone writes the chunk
        files and shows the progress bar; the results are bitwise those of one process.
        Every Dask worker must run this jaxvs (version and source), jax and jaxlib on the
        same platform: checked before any chunk runs. Not with ``jax.distributed``.

    Returns:
      A :class:`StudyResult` with the metrics of every run (``None`` while incomplete).
    """
    _check_args(n_runs, chunk, max_chunks, resume, overwrite, noisy, noise_seed)
    n_runs, chunk = int(n_runs), int(chunk)
    if noise_index is not None:
        noise_index = np.asarray(noise_index)
        if noise_index.shape != (n_runs,) or not np.issubdtype(noise_index.dtype, np.integer):
            raise StudyError(f"noise_index must be {n_runs} integers (one per run), got shape "
                             f"{noise_index.shape} of {noise_index.dtype}")
    t_start = time.perf_counter()
    if executor is not None and jax.process_count() > 1:
        raise StudyError(f"executor= (chunks as the tasks of a Dask cluster or another "
                         f"executor) and jax.distributed ({jax.process_count()} processes) "
                         f"exclude each other: give one of them")
    devices, local = slots()
    n_dev = len(devices)
    n_chunks = -(-n_runs // chunk)
    t_validate = [0.0]
    why = "noisy=False" if noisy is False else "its first chunk has none"
    opts = Stream(n_runs=n_runs, chunk=chunk, noisy=True, noise_seed=noise_seed,
                  noise_index=noise_index, desc=desc)

    def prepared(c):
        """Chunk ``c`` built and validated (a bad sample names its run and field)."""
        t0 = time.perf_counter()
        idx = opts.runs_of(c)
        batch = validate_batch(build(idx), idx)
        check_noise(batch, idx, opts.noisy, why)
        t_validate[0] += time.perf_counter() - t0
        return batch

    first = None  # the first chunk decides whether runs draw noise, unless the caller says
    if noisy is None:
        first = prepared(0)
        noisy = bool(has_noise(first).any())
    opts.noisy = bool(noisy)
    if noisy and noise_seed is None:
        raise StudyError("pixel_noise > 0 needs a noise_seed")

    # As write_json stores it, so that a saved config compares equal on resume.
    config = saved_config(config, n_runs, chunk)
    opts.config_sum = config_checksum(config)
    opts.show = bool(progress) and jax.process_index() == 0
    pool = None
    if executor is not None:  # connected and every worker checked before the folder
        pool = executors.pool(executor, executors.identity(), out_dir)
    metrics = {}  # {name: (n_runs,)}, filled chunk by chunk
    done = np.zeros(n_chunks, bool)

    def store(c, res):
        lo = c * chunk
        for k, v in res.items():
            if k not in metrics:
                metrics[k] = np.empty(n_runs, np.asarray(v).dtype)
            metrics[k][lo:lo + np.size(v)] = v
        done[c] = True

    set_aside, held = [], []
    named = watchdog._OUT[0]
    try:
        if out_dir is not None:
            watchdog.set_out(out_dir)  # a lost process: these chunks are kept
            opts.out_dir = out_dir
            info, arrays = on_main(lambda: prepare_out_dir(out_dir, config, n_runs, chunk,
                                                           resume, overwrite, held))
            set_aside = info["set_aside"]
            by_chunk = {}
            for key, v in arrays.items():
                c, k = key.split("/", 1)
                by_chunk.setdefault(int(c), {})[k] = v
            for c in info["done"]:
                store(c, by_chunk[c])
        n_loaded = int(done.sum())
        todo = np.flatnonzero(~done)
        if max_chunks is not None:
            todo = todo[:max_chunks]
        opts.n_done = int(np.minimum(chunk, n_runs - np.flatnonzero(done) * chunk).sum())
        if pool is None:
            t_compile, t_run, simulated = _stream(todo, first, prepared, opts, local, n_dev,
                                                  store)
            ran = dict(devices=n_dev, processes=jax.process_count(),
                       per_device_batch=per_device_batch(min(chunk, n_runs), n_dev))
        else:
            if todo.size and not (first is not None and todo[0] == 0):
                prepared(int(todo[0]))  # the first chunk to run: a bad sample before any task
            task = executors.ChunkTask(build=build, n_runs=n_runs, chunk=chunk,
                                       noisy=opts.noisy, noise_seed=noise_seed,
                                       noise_index=noise_index, why=why,
                                       x64=bool(jax.config.jax_enable_x64),
                                       expect=pool.expect)
            t_compile, t_run, simulated, ran = executors.stream(todo, opts, pool, task, store,
                                                                t_validate)
    finally:
        for key in held:
            release_lock(key)
        watchdog.set_out(named)

    complete = bool(done.all())
    n_new = int(np.minimum(chunk, n_runs - todo * chunk).sum())
    timings = dict(validate_s=t_validate[0], compile_s=t_compile, run_s=t_run,
                   runs_computed=int(n_new), runs_simulated=int(simulated),
                   runs_per_s=n_new / t_run if t_run > 0 else None, **ran,
                   total_s=time.perf_counter() - t_start)
    return StudyResult(metrics=metrics if complete else None, complete=complete,
                       n_runs=n_runs, config=config, timings=timings, chunks_loaded=n_loaded,
                       chunks_run=len(todo), set_aside=set_aside)


def _stream(todo, first, prepared, opts, local, n_dev, store):
    """Run the chunks ``todo`` in order on this process's devices, each launched
    (asynchronously) before the previous one is collected; returns ``(compile s, run s, runs
    simulated)``."""

    def start(c, batch):
        idx = opts.runs_of(c)
        size = per_device_batch(idx.size, n_dev) * n_dev
        launched, t_c, n_sim = launch(pad(batch, size), idx.size, local, n_dev,
                                      opts.keys(idx, size), compiled=_programs)
        return launched, t_c, n_sim

    def finish(c, launched):
        m = local_metrics(launched, local)
        if jax.process_count() > 1:
            m = collective(multihost_utils.process_allgather, m, tiled=True)
        idx = opts.runs_of(c)
        res = result(m, idx.size, launched)
        opts.write(c, idx, res)
        store(c, res)
        bar.update(idx.size)

    t_compile = 0.0
    simulated = 0  # runs simulated, padding included (devices with real runs only)
    t_run0 = time.perf_counter()
    bar = opts.bar()
    try:
        pending = None  # dispatch chunk k+1 before waiting on chunk k (async dispatch)
        for c in todo:
            c = int(c)
            try:
                batch = first if (c == 0 and first is not None) else prepared(c)
            except ValueError:  # a bad sample: keep the chunk that runs, then say so
                if pending is not None:
                    finish(*pending)
                raise
            out, t_c, n_sim = start(c, batch)
            del batch
            t_compile += t_c
            simulated += n_sim
            if pending is not None:
                finish(*pending)
            pending = (c, out)
        if pending is not None:
            finish(*pending)
    finally:
        bar.close()
    return t_compile, time.perf_counter() - t_run0 - t_compile, simulated


def constant_build(sc: Scenario):
    """A ``build`` function giving ``sc`` for every run index (e.g. the nominal run)."""
    return lambda indices: broadcast(sc, np.size(indices))


def simulate_runs(build, indices, *, save_every=20, noise_seed=None):
    """Replay runs ``indices`` with decimated trajectories (every ``save_every`` steps).

    Returns a :class:`~jaxvs.Rollout` with NumPy leaves and a leading run axis
    ``len(indices)``; samples after a failure are NaN. Because runs are keyed, these are the
    same runs as in the study. The batch is padded to a multiple of :data:`LANE` runs, as in
    :func:`run_study`, and run on the default device of this process (no collective: every
    process may call it, or one alone).
    """
    if not is_integer(save_every) or save_every < 1:
        raise StudyError(f"save_every must be an integer >= 1, got {save_every!r}")
    save_every = int(save_every)
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size == 0:
        raise StudyError("simulate_runs needs at least one run index")
    batch = validate_batch(build(idx), idx)
    n = idx.size
    size = per_device_batch(n, 1)
    batch, idx = pad(batch, size), np.concatenate([idx, np.repeat(idx[:1], size - n)])
    ensure_room()
    if np.any(np.asarray(batch.sensor.pixel_noise) > 0):
        if noise_seed is None:
            raise StudyError("pixel_noise > 0 needs a noise_seed")
        base = jax.random.PRNGKey(int(noise_seed))
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(idx)
        out = _traj_fn(save_every, True)(batch, keys)
    else:
        out = _traj_fn(save_every, False)(batch, None)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], out)


@functools.lru_cache(maxsize=None)
def _traj_fn(save_every, noisy):
    return jax.jit(jax.vmap(lambda sc, k: simulate(sc, save_every=save_every, key=k),
                            in_axes=(0, 0 if noisy else None)))
