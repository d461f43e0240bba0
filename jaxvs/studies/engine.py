"""The study engine: runs streamed in chunks through one compiled, sharded, vmapped simulator.

A study is ``n_runs`` closed loops (docs/model.md §8), each a :class:`~jaxvs.Scenario` that is a pure
function of its run index (``build(indices)``; keyed sampling, :mod:`jaxvs.uncertainty`). Runs
are streamed in chunks of ``chunk`` scenarios through one compiled ``jit(shard_map(vmap(
simulate)))`` whose batch axis is split over every device of ``jax.devices()`` (a 1-D
:class:`jax.sharding.Mesh`, axis ``"batch"``; a chunk is padded to a multiple of the device
count). Only the summary :class:`~jaxvs.Metrics` of a run are kept, so memory is bounded by the
chunk, not the study. Compiled programs are cached by batch structure and shapes.

With ``out_dir``, each finished chunk is written atomically to ``out_dir/chunks/`` (npz) next
to ``out_dir/study_config.json``; ``resume=True`` loads the finished chunks (after checking
that the saved config equals the current one) and runs only the rest, so an interrupted
study (Ctrl-C, crash, ``max_chunks``) completes to the same result as an uninterrupted one.

Multi-host: call :func:`init_distributed` (``jax.distributed.initialize``) first in every
process. ``jax.devices()`` is then the global device list; each process builds the whole
chunk (cheap and deterministic), hands its devices their shards
(``jax.make_array_from_callback``), the results are gathered on every process
(``multihost_utils.process_allgather``) and process 0 alone writes files and shows progress.
``out_dir`` must be on a filesystem process 0 can write; resume decisions are broadcast from
process 0.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._io import _jsonable, write_json, write_npz
from ..batching import broadcast, pad, validate_batch
from ..errors import StudyError
from ..rollout import METRIC_NAMES
from ..rollout import simulate
from ..scenario import Scenario


def init_distributed(**kwargs):
    """``jax.distributed.initialize(**kwargs)`` (coordinator address, process count and id;
    on SLURM / cloud TPU they are detected). Call once per process before any JAX work."""
    jax.distributed.initialize(**kwargs)
    return jax.process_index(), jax.process_count()


@dataclasses.dataclass
class StudyResult:
    """Per-run results of a batched study.

    ``metrics``: ``{name: (n_runs,)}`` for every :class:`~jaxvs.Metrics` field plus
    ``obstacle_r`` (m, each run's zone radius); ``complete``: all chunks done (False after
    ``max_chunks``; then ``metrics`` is ``None``); ``timings`` in s; ``config`` as saved.
    """

    metrics: dict | None
    complete: bool
    n_runs: int
    config: dict
    timings: dict
    chunks_loaded: int = 0
    chunks_run: int = 0


def _mesh():
    devices = jax.devices()
    return Mesh(np.array(devices), ("batch",)), len(devices)


def _to_global(tree, sharding):
    """NumPy leaves (global batch) → global jax arrays sharded along axis 0 (multi-host safe)."""
    return jax.tree_util.tree_map(
        lambda a: jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx]), tree)


def _to_host(tree):
    def get(x):
        if x.is_fully_addressable:
            return np.asarray(x)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return jax.tree_util.tree_map(get, tree)


_COMPILED = {}


def _metrics_of(sc, key):
    return simulate(sc, save_every=0, key=key).metrics


def _compiled(batch, keys, mesh):
    """AOT-compiled ``jit(shard_map(vmap(simulate)))`` for this batch structure, cached;
    returns ``(executable, compile seconds)`` (0 on a cache hit).

    ``shard_map`` (rather than letting the partitioner split a global ``vmap``) makes every
    device run the very program a single device runs on its shard, so the sharded result is
    bitwise equal to the one-device result (the auto-partitioned program differed in the
    last ulp for some runs). ``check_vma=False``: the scan carry of :func:`simulate` starts
    from constants, which the varying-axis type check would reject."""
    sig = (jax.tree_util.tree_structure(batch),
           tuple((a.shape, a.dtype) for a in jax.tree_util.tree_leaves(batch)),
           keys is None, tuple(d.id for d in mesh.devices.flat))
    if sig in _COMPILED:
        return _COMPILED[sig], 0.0
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    spec = PartitionSpec("batch")
    if keys is None:
        local = jax.shard_map(lambda sc: jax.vmap(_metrics_of, in_axes=(0, None))(sc, None),
                              mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)
        fn = jax.jit(lambda sc, _: local(sc), in_shardings=(sharding, None),
                     out_shardings=sharding)
    else:
        local = jax.shard_map(jax.vmap(_metrics_of), mesh=mesh, in_specs=(spec, spec),
                              out_specs=spec, check_vma=False)
        fn = jax.jit(local, in_shardings=(sharding, sharding), out_shardings=sharding)
    t0 = time.perf_counter()
    exe = fn.lower(batch, keys).compile()
    _COMPILED[sig] = exe
    return exe, time.perf_counter() - t0


def check_chunk(chunk):
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise StudyError(f"chunk (runs per chunk) must be an integer >= 1, got {chunk!r}")


def _chunk_path(out_dir, c):
    return Path(out_dir) / "chunks" / f"chunk_{c:06d}.npz"


def _prepare_out_dir(out_dir, config, n_chunks, resume, overwrite):
    """Write or check ``study_config.json``; return the done-chunk mask (process 0 decides)."""
    done = np.zeros(n_chunks, bool)
    if out_dir is None:
        return done
    out_dir = Path(out_dir)
    cfg_path = out_dir / "study_config.json"
    if jax.process_index() == 0:
        existing = sorted((out_dir / "chunks").glob("chunk_*.npz"))
        if resume and cfg_path.exists():
            saved = json.loads(cfg_path.read_text())
            if saved != config:
                diff = sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))
                raise StudyError(f"cannot resume in {out_dir}: the saved study config differs "
                                 f"in {diff}; use the same settings or another --out")
            done = np.array([_chunk_path(out_dir, c).exists() for c in range(n_chunks)])
        elif existing and not overwrite:
            raise StudyError(f"{out_dir} already holds {len(existing)} chunk files of a "
                             f"study; pass resume=True (--resume) to continue it or "
                             f"overwrite=True (--overwrite) to start over")
        else:
            for p in existing:
                p.unlink()
        write_json(cfg_path, config)
    if jax.process_count() > 1:
        done = np.asarray(multihost_utils.broadcast_one_to_all(done)).astype(bool)
    return done


def run_study(build, n_runs, *, chunk=256, config=None, out_dir=None, resume=False,
              overwrite=False, max_chunks=None, noise_seed=None, progress=True,
              desc="runs") -> StudyResult:
    """Stream runs ``0 … n_runs-1`` through the sharded, vmapped simulator.

    Every chunk is built and validated before anything is compiled.

    Args:
      build: ``build(indices) -> Scenario``, the batched scenario (NumPy leaves, leading axis
        ``len(indices)``) of those runs; a pure function of the indices.
      n_runs: number of runs (>= 1).
      chunk: runs per compiled call and per chunk file; bounds memory.
      config: JSON-able description of the study, saved and compared on resume.
      out_dir: folder for ``study_config.json`` and ``chunks/`` (None: keep nothing).
      resume: load the chunks finished in ``out_dir`` (same config) and run the rest.
      overwrite: discard chunk files of an earlier study in ``out_dir``.
      max_chunks: stop after running this many new chunks (an interruption, for tests).
      noise_seed: run ``i`` draws pixel noise from ``fold_in(PRNGKey(noise_seed), i)``;
        needed only when a run has ``sensor.pixel_noise > 0``.
      progress: show a progress bar (process 0 only).
      desc: label of the progress bar.

    Returns:
      A :class:`StudyResult` with the metrics of every run (``None`` while incomplete).
    """
    check_chunk(chunk)
    if not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
        raise StudyError(f"n_runs must be an integer >= 1, got {n_runs!r}")
    if max_chunks is not None and max_chunks < 0:
        raise StudyError(f"max_chunks must be >= 0, got {max_chunks!r}")
    t_start = time.perf_counter()
    mesh, n_dev = _mesh()
    # Per-device shard >= 2 runs: XLA specialises a size-1 batch axis, which changes float
    # rounding at the ulp level; with >= 2 the results were bitwise equal for every shard
    # size tried (CPU), so they do not depend on the chunk size or the device count.
    padded = max(2, -(-chunk // n_dev)) * n_dev
    n_chunks = -(-n_runs // chunk)
    ranges = [np.arange(c * chunk, min((c + 1) * chunk, n_runs)) for c in range(n_chunks)]

    # Validate everything first: a bad sample fails here, not after hours (and before jit).
    noisy = False
    for idx in ranges:
        b = validate_batch(build(idx), idx)
        noisy |= bool(np.any(np.asarray(b.sensor.pixel_noise) > 0))
    if noisy and noise_seed is None:
        raise StudyError("pixel_noise > 0 needs a noise_seed")
    t_validate = time.perf_counter() - t_start

    # As write_json stores it, so that a saved config compares equal on resume.
    config = _jsonable({**(config or {}), "n_runs": int(n_runs), "chunk": int(chunk)})
    done = _prepare_out_dir(out_dir, config, n_chunks, resume, overwrite)
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    main = jax.process_index() == 0

    results = [None] * n_chunks
    for c in np.flatnonzero(done):
        with np.load(_chunk_path(out_dir, c)) as z:
            if not np.array_equal(z["indices"], ranges[c]):
                raise StudyError(f"chunk file {_chunk_path(out_dir, c)} holds other runs")
            results[c] = {k: z[k] for k in z.files if k != "indices"}
    todo = [c for c in range(n_chunks) if not done[c]]
    if max_chunks is not None:
        todo = todo[:max_chunks]

    def launch(c):
        idx = ranges[c]
        batch = pad(build(idx), padded)
        keys = None
        if noisy:
            base = jax.random.PRNGKey(int(noise_seed))
            pidx = np.concatenate([idx, np.repeat(idx[:1], padded - idx.size)])
            keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(pidx))
        args = _to_global((batch, keys) if noisy else (batch,), sharding)
        exe, t_c = _compiled(args[0], args[1] if noisy else None, mesh)
        out = exe(*args) if noisy else exe(args[0], None)
        return (out, np.asarray(batch.obstacle.r)[:idx.size]), t_c

    def finish(c, out):
        out, r = out
        m = _to_host(out)
        n = ranges[c].size
        res = {k: np.asarray(getattr(m, k))[:n] for k in METRIC_NAMES}
        res["obstacle_r"] = r
        if out_dir is not None and main:
            write_npz(_chunk_path(out_dir, c), indices=ranges[c], **res)
        results[c] = res

    from tqdm.auto import tqdm

    t_compile = 0.0
    t_run0 = time.perf_counter()
    bar = tqdm(total=n_runs, initial=sum(r.size for r, d in zip(ranges, done) if d),
               unit="run", desc=desc, disable=not (progress and main), smoothing=0.05)
    try:
        pending = None  # dispatch chunk k+1 before waiting on chunk k (async dispatch)
        for c in todo:
            out, t_c = launch(c)
            t_compile += t_c
            if pending is not None:
                finish(*pending)
                bar.update(ranges[pending[0]].size)
            pending = (c, out)
        if pending is not None:
            finish(*pending)
            bar.update(ranges[pending[0]].size)
    finally:
        bar.close()
    t_run = time.perf_counter() - t_run0 - t_compile

    complete = all(r is not None for r in results)
    metrics = ({k: np.concatenate([r[k] for r in results]) for k in results[0]}
               if complete else None)
    n_new = sum(ranges[c].size for c in todo)
    timings = dict(validate_s=t_validate, compile_s=t_compile, run_s=t_run,
                   runs_computed=int(n_new), runs_per_s=n_new / t_run if t_run > 0 else None,
                   devices=n_dev, padded_chunk=int(padded),
                   total_s=time.perf_counter() - t_start)
    return StudyResult(metrics=metrics, complete=complete, n_runs=int(n_runs), config=config,
                       timings=timings, chunks_loaded=int(done.sum()), chunks_run=len(todo))


def constant_build(sc: Scenario):
    """A ``build`` function giving ``sc`` for every run index (e.g. the nominal run)."""
    return lambda indices: broadcast(sc, np.size(indices))


def simulate_runs(build, indices, *, save_every=20, noise_seed=None):
    """Replay runs ``indices`` with decimated trajectories (every ``save_every`` steps).

    Returns a :class:`~jaxvs.Rollout` with NumPy leaves and a leading run axis
    ``len(indices)``; samples after a failure are NaN. Because runs are keyed, these are the
    same runs as in the study.
    """
    if not isinstance(save_every, int) or save_every < 1:
        raise StudyError(f"save_every must be an integer >= 1, got {save_every!r}")
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    batch = validate_batch(build(idx), idx)
    n = idx.size
    if n == 1:  # as in run_study: no size-1 batch axis (same rounding as in the study)
        batch, idx = pad(batch, 2), np.repeat(idx, 2)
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
