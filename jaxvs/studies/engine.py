"""The study engine: runs streamed in chunks through one compiled, vmapped simulator per
device.

A study is ``n_runs`` closed loops (docs/model.md §8), each a :class:`~jaxvs.Scenario` that is
a pure function of its run index (``build(indices)``; keyed sampling,
:mod:`jaxvs.studies.uncertainty`). Runs are streamed in chunks of ``chunk`` scenarios. A chunk is
split into equal slices, one per device of ``jax.devices()``; every slice holds a multiple of
:data:`LANE` runs (the chunk is padded to ``n_devices * LANE * ceil(n / (n_devices * LANE))``
runs, no more) and is placed on its device (:class:`jax.sharding.SingleDeviceSharding`) and
run by that device's compiled ``jit(vmap(simulate))``, all devices at once (asynchronous
dispatch). Only the summary :class:`~jaxvs.Metrics` of a run are kept, so memory is bounded by
the chunk, not the study. Compiled programs are cached by batch structure, shapes and device.

Determinism (docs/bad_inputs.md): every device runs the one-device program, never an SPMD
partition of it, and a run's lane in a vector of :data:`LANE` runs does not change its
rounding, so a study's metrics are bitwise the same whatever the chunk size, the device count
or the process count, on the same platform and jaxlib (checked by tests/test_studies.py and
tests/test_distributed.py). The config saved beside the chunks records the platform, device
kind and jaxlib (``numerics``) and a resume refuses to mix them.

With ``out_dir``, each finished chunk is written atomically to ``out_dir/chunks/`` (npz) next
to ``out_dir/study_config.json``; ``resume=True`` loads the finished chunks (after checking
that the saved config equals the current one) and runs only the rest, so an interrupted
study (Ctrl-C, crash, ``max_chunks``) completes to the same result as an uninterrupted one. A
chunk file that cannot be read, or does not hold its runs, is set aside (renamed
``*.corrupt``, never deleted) with a :class:`StudyWarning` naming it, and its runs are
computed again.

Multi-process (``jax.distributed``): call :func:`init_distributed` first in every process and
make the same calls in every process. ``jax.devices()`` is then the global device list; each
process builds the whole chunk (cheap and deterministic), runs the slices of its own devices,
and the slices are gathered on every process (``multihost_utils.process_allgather``). Process
0 alone reads and writes files and shows progress; what it finds (resume state, a file error)
is broadcast (:func:`on_main`), so an error stops every process with the same message.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import SingleDeviceSharding

from .._io import _jsonable, check_out_dir, write_json, write_npz
from ..sim.batch import broadcast, pad, take, validate_batch
from ..errors import StudyError
from ..sim.rollout import METRIC_NAMES
from ..sim.rollout import simulate
from ..sim.scenario import Scenario

# Runs per device are padded to a multiple of LANE. On XLA:CPU (256-bit vectors: 8 float32
# or 4 float64 lanes) a per-device batch that is not a multiple of 8 rounds some runs
# differently (the vector loop's remainder, measured for sizes 9, 10 and 12); multiples of 8
# gave bitwise equal runs for every size and lane position tried (docs/bad_inputs.md).
LANE = 8


class StudyWarning(UserWarning):
    """Something a study did on its own and says: a chunk file set aside and recomputed."""


def init_distributed(**kwargs):
    """``jax.distributed.initialize(**kwargs)`` (coordinator address, process count and id;
    on SLURM / cloud TPU they are detected) before any JAX work; returns ``(process index,
    process count)``. Once started, a second call only checks ``num_processes`` and
    ``process_id`` against the running setup (so that several studies can run in one
    process)."""
    if jax.distributed.is_initialized():
        now = {"num_processes": jax.process_count(), "process_id": jax.process_index()}
        bad = {k: v for k, v in kwargs.items() if k in now and v is not None and v != now[k]}
        if bad:
            raise StudyError(f"jax.distributed already runs with {now}, not {bad}")
    else:
        jax.distributed.initialize(**kwargs)
    return jax.process_index(), jax.process_count()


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


# --- processes -------------------------------------------------------------------------------

def on_main(fn):
    """Run ``fn()`` on process 0 only and give its result to every process.

    ``fn`` returns ``(info, arrays)``: a JSON-able ``info`` and a dict of NumPy arrays (sent
    bit for bit, any dtype). With one process this is just ``fn()``. With several, an
    exception in ``fn`` is re-raised on process 0 and raised on every other process as a
    :class:`StudyError` with the same message, so no process waits for one that stopped.
    """
    if jax.process_count() == 1:
        return fn()
    main = jax.process_index() == 0
    data = b""
    error = None
    if main:
        try:
            info, arrays = fn()
            meta = json.dumps({"info": info}).encode()
        except Exception as exc:  # noqa: BLE001 (every process must hear of it)
            error = exc
            info, arrays = None, {}
            meta = json.dumps({"error": str(exc) or type(exc).__name__}).encode()
        buf = io.BytesIO()
        np.savez(buf, __meta__=np.frombuffer(meta, np.uint8), **arrays)
        data = buf.getvalue()
    n = int(multihost_utils.broadcast_one_to_all(np.array([len(data)], np.int32))[0])
    size = 1 << max(10, (n - 1).bit_length())  # few distinct shapes: few compiled broadcasts
    raw = np.zeros(size, np.uint8)
    if main:
        raw[:n] = np.frombuffer(data, np.uint8)
    raw = np.asarray(multihost_utils.broadcast_one_to_all(raw), np.uint8)
    if main:
        if error is not None:
            raise error
        return info, arrays
    with np.load(io.BytesIO(raw[:n].tobytes())) as z:
        meta = json.loads(z["__meta__"].tobytes())
        arrays = {k: z[k] for k in z.files if k != "__meta__"}
    if "error" in meta:
        raise StudyError(meta["error"])
    return meta["info"], arrays


def _slots():
    """The global device order (by process, then id) and this process's slot numbers."""
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    counts = {}
    for d in devices:
        counts[d.process_index] = counts.get(d.process_index, 0) + 1
    if len(set(counts.values())) > 1:
        raise StudyError(f"every process needs the same number of devices, got {counts} "
                         f"(process: devices)")
    me = jax.process_index()
    local = [(g, d) for g, d in enumerate(devices) if d.process_index == me]
    return devices, local


def numerics():
    """What a study's float results depend on beyond its config: platform, device kind and
    jaxlib (recorded in the config; a resume refuses to mix them)."""
    d = jax.devices()[0]
    from .._io import _version

    return {"platform": d.platform, "device_kind": d.device_kind,
            "jaxlib": _version("jaxlib"), "lane": LANE}


# --- compiled programs -----------------------------------------------------------------------

_COMPILED = {}


def _metrics_of(sc, key):
    return simulate(sc, save_every=0, key=key).metrics


_OUT_SHAPES = {}


def _specs(batch, noisy, device=None):
    sh = None if device is None else SingleDeviceSharding(device)
    spec = lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype,  # noqa: E731
                                          sharding=sh)
    n = np.shape(jax.tree_util.tree_leaves(batch)[0])[0]
    keys = jax.ShapeDtypeStruct((n, 2), np.uint32, sharding=sh) if noisy else None
    return jax.tree_util.tree_map(spec, batch), keys


def _fn(noisy):
    # XLA's default vector width: the bitwise independence of the per-device batch (LANE)
    # is measured for it (512-bit vectors, jaxvs.compiler_options(), round a batch of 8
    # differently from one of 16)
    return jax.jit(jax.vmap(_metrics_of, in_axes=(0, 0 if noisy else None)))


def _signature(batch, noisy):
    leaves = jax.tree_util.tree_leaves(batch)
    return (jax.tree_util.tree_structure(batch),
            tuple((np.shape(a), np.asarray(a).dtype) for a in leaves), noisy)


def _programs(batch, noisy, devices):
    """AOT-compiled ``jit(vmap(simulate))`` for a per-device batch like ``batch`` on every
    device of ``devices`` (``[(slot, device)]``), cached; returns ``({slot: executable},
    compile seconds)`` (0 on a cache hit). The devices compile in parallel threads."""
    sig = _signature(batch, noisy)
    todo = [(g, d) for g, d in devices if (sig, d.id) not in _COMPILED]
    t0 = time.perf_counter()
    if todo:
        fn = _fn(noisy)
        lowered = [fn.lower(*_specs(batch, noisy, d)) for _, d in todo]
        with ThreadPoolExecutor(len(todo)) as pool:  # XLA compiles without the GIL
            exes = list(pool.map(lambda low: low.compile(), lowered))
        for (g, d), exe in zip(todo, exes):
            _COMPILED[(sig, d.id)] = exe
    return ({g: _COMPILED[(sig, d.id)] for g, d in devices},
            time.perf_counter() - t0 if todo else 0.0)


def _out_shapes(batch, noisy):
    """The metrics' shapes and dtypes for a per-device batch like ``batch`` (for the slices
    of devices that get no real run and are not run)."""
    sig = _signature(batch, noisy)
    if sig not in _OUT_SHAPES:
        _OUT_SHAPES[sig] = jax.eval_shape(_fn(noisy), *_specs(batch, noisy))
    return _OUT_SHAPES[sig]


def per_device_batch(n, n_devices):
    """Runs per device for a chunk of ``n`` runs: the least multiple of :data:`LANE` that
    holds ``n / n_devices``."""
    return LANE * max(1, -(-n // (n_devices * LANE)))


# --- chunk files -----------------------------------------------------------------------------

def check_chunk(chunk):
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise StudyError(f"chunk (runs per chunk) must be an integer >= 1, got {chunk!r}")


def _chunk_path(out_dir, c):
    return Path(out_dir) / "chunks" / f"chunk_{c:06d}.npz"


def _read_chunk(path, idx):
    """The metrics of a chunk file, or raise ``ValueError`` saying why it cannot be used."""
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            res = {k: np.asarray(z[k]) for k in files}
    except Exception as exc:  # noqa: BLE001 (truncated, empty, random bytes, bad CRC, ...)
        text = str(exc) or type(exc).__name__
        raise ValueError(f"not a readable npz file: {type(exc).__name__}: {text}") from exc
    missing = sorted({"indices", "obstacle_r", *METRIC_NAMES} - files)
    if missing:
        raise ValueError(f"lacks {', '.join(missing)}")
    if not np.array_equal(res.pop("indices"), idx):
        raise ValueError(f"does not hold runs {idx[0]}-{idx[-1]}")
    bad = sorted(k for k, v in res.items() if v.shape != idx.shape)
    if bad:
        raise ValueError(f"{', '.join(bad)} not of shape {idx.shape}")
    return res


def _set_aside(path):
    """Rename ``path`` to ``path.corrupt`` (``.corrupt.1``, ... if taken); return the name."""
    new = path.with_name(path.name + ".corrupt")
    k = 0
    while new.exists():
        k += 1
        new = path.with_name(f"{path.name}.corrupt.{k}")
    os.replace(path, new)
    return new


def _config_diff(saved, config):
    return sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))


def _prepare_out_dir(out_dir, config, ranges, resume, overwrite):
    """Process 0: check the folder, write or check ``study_config.json``, load the finished
    chunks. Returns ``(info, arrays)``: ``info = {"done": [chunk, ...], "set_aside": [...]}``
    and ``arrays = {"<chunk>/<metric>": values}``."""
    out_dir = check_out_dir(out_dir, "out_dir")
    cfg_path = out_dir / "study_config.json"
    existing = sorted((out_dir / "chunks").glob("chunk_*.npz"))
    done, set_aside, arrays = [], [], {}
    if resume and cfg_path.exists():
        try:
            saved = json.loads(cfg_path.read_text())
        except (OSError, ValueError) as exc:
            raise StudyError(f"cannot resume in {out_dir}: {cfg_path} is unreadable ({exc}); "
                             f"its chunks cannot be matched to a study: use another --out, "
                             f"or --overwrite to start over") from exc
        if not isinstance(saved, dict) or saved != config:
            diff = _config_diff(saved, config) if isinstance(saved, dict) else ["(all)"]
            hint = (" (the results were computed with other numerics: platform, device kind "
                    "or jaxlib; mixing them would not be bitwise reproducible)"
                    if diff == ["numerics"] else "")
            raise StudyError(f"cannot resume in {out_dir}: the saved study config differs "
                             f"in {diff}{hint}; use the same settings or another --out")
        for c, idx in enumerate(ranges):
            path = _chunk_path(out_dir, c)
            if not path.exists():
                continue
            try:
                res = _read_chunk(path, idx)
            except ValueError as exc:
                moved = _set_aside(path)
                note = {"file": str(path), "moved_to": str(moved), "reason": str(exc),
                        "runs": [int(idx[0]), int(idx[-1])]}
                set_aside.append(note)
                warnings.warn(f"chunk file {path} cannot be used ({exc}); moved it to "
                              f"{moved.name} and computing its runs {idx[0]}-{idx[-1]} again",
                              StudyWarning, stacklevel=4)
                continue
            done.append(c)
            arrays.update({f"{c}/{k}": v for k, v in res.items()})
    elif existing and not overwrite:
        if resume:
            raise StudyError(f"cannot resume in {out_dir}: it holds {len(existing)} chunk "
                             f"files but no study_config.json, so they cannot be matched to "
                             f"this study; use another --out, or --overwrite to start over")
        raise StudyError(f"{out_dir} already holds {len(existing)} chunk files of a "
                         f"study; pass resume=True (--resume) to continue it or "
                         f"overwrite=True (--overwrite) to start over")
    else:
        for p in existing:
            p.unlink()
    write_json(cfg_path, config)
    return {"done": done, "set_aside": set_aside}, arrays


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def run_study(build, n_runs, *, chunk=256, config=None, out_dir=None, resume=False,
              overwrite=False, max_chunks=None, noise_seed=None, noise_index=None,
              progress=True, desc="runs") -> StudyResult:
    """Stream runs ``0 … n_runs-1`` through the vmapped simulator on every device.

    Every chunk is built and validated, and ``out_dir`` checked, before anything is compiled.

    Args:
      build: ``build(indices) -> Scenario``, the batched scenario (NumPy leaves, leading axis
        ``len(indices)``) of those runs; a pure function of the indices.
      n_runs: number of runs (>= 1).
      chunk: runs per chunk file; a chunk is one call per device, so it bounds memory.
      config: JSON-able description of the study, saved and compared on resume.
      out_dir: folder for ``study_config.json`` and ``chunks/`` (None: keep nothing).
      resume: load the chunks finished in ``out_dir`` (same config) and run the rest.
      overwrite: discard chunk files of an earlier study in ``out_dir``.
      max_chunks: stop after running this many new chunks (an interruption, for tests).
      noise_seed: run ``i`` draws pixel noise from ``fold_in(PRNGKey(noise_seed), i)``;
        needed only when a run has ``sensor.pixel_noise > 0``.
      noise_index: integers ``(n_runs,)``: run ``i`` draws its noise from
        ``fold_in(PRNGKey(noise_seed), noise_index[i])`` instead (a re-run of chosen runs of
        a study with the study's own noise: ``build(idx)`` builds study runs
        ``noise_index[idx]``).
      progress: show a progress bar (process 0 only).
      desc: label of the progress bar.

    Returns:
      A :class:`StudyResult` with the metrics of every run (``None`` while incomplete).
    """
    check_chunk(chunk)
    if isinstance(n_runs, bool) or not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
        raise StudyError(f"n_runs must be an integer >= 1, got {n_runs!r}")
    if max_chunks is not None and (isinstance(max_chunks, bool) or not isinstance(
            max_chunks, (int, np.integer)) or max_chunks < 0):
        raise StudyError(f"max_chunks must be an integer >= 0, got {max_chunks!r}")
    if resume and overwrite:
        raise StudyError("resume and overwrite exclude each other: resume continues the study "
                         "in out_dir, overwrite discards it")
    if noise_index is not None:
        noise_index = np.asarray(noise_index)
        if noise_index.shape != (n_runs,) or not np.issubdtype(noise_index.dtype, np.integer):
            raise StudyError(f"noise_index must be {n_runs} integers (one per run), got shape "
                             f"{noise_index.shape} of {noise_index.dtype}")
    t_start = time.perf_counter()
    devices, local = _slots()
    n_dev = len(devices)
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
    config = _jsonable({**(config or {}), "n_runs": int(n_runs), "chunk": int(chunk),
                        "numerics": numerics()})
    main = jax.process_index() == 0
    results = [None] * n_chunks
    set_aside = []
    if out_dir is not None:
        info, arrays = on_main(lambda: _prepare_out_dir(out_dir, config, ranges, resume,
                                                        overwrite))
        set_aside = info["set_aside"]
        for c in info["done"]:
            results[c] = {k.split("/", 1)[1]: v for k, v in arrays.items()
                          if k.split("/", 1)[0] == str(c)}
    done = np.array([r is not None for r in results])
    todo = [c for c in range(n_chunks) if not done[c]]
    if max_chunks is not None:
        todo = todo[:max_chunks]
    base_key = jax.random.PRNGKey(int(noise_seed)) if noisy else None

    def launch(c):
        idx = ranges[c]
        per = per_device_batch(idx.size, n_dev)
        batch = pad(build(idx), per * n_dev)
        keys = None
        if noisy:
            pidx = np.concatenate([idx, np.repeat(idx[:1], per * n_dev - idx.size)])
            if noise_index is not None:
                pidx = noise_index[pidx]
            keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(base_key, i))(pidx))
        one = take(batch, np.arange(per))
        work = [(g, d) for g, d in local if g * per < idx.size]  # others hold padding only
        exes, t_c = _programs(one, noisy, work)
        outs = {}
        for g, d in work:
            sl = np.arange(g * per, (g + 1) * per)
            x = jax.device_put(take(batch, sl), d)
            k = jax.device_put(keys[sl], d) if noisy else None
            outs[g] = exes[g](x, k)
        r = np.asarray(batch.obstacle.r)[:idx.size]
        shapes = _out_shapes(one, noisy) if len(work) < len(local) else None
        return (outs, shapes, r), t_c, min(n_dev, -(-idx.size // per)) * per

    def finish(c, launched):
        outs, shapes, r = launched
        parts = []
        for g, _ in local:
            if g in outs:
                parts.append(_host(outs[g]))
            else:  # not run: a placeholder of the right shape, cut off below
                parts.append(jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype),
                                                    shapes))
        m = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
        if jax.process_count() > 1:
            m = multihost_utils.process_allgather(m, tiled=True)
        n = ranges[c].size
        res = {k: np.asarray(getattr(m, k))[:n] for k in METRIC_NAMES}
        res["obstacle_r"] = r
        if out_dir is not None:
            def write():
                write_npz(_chunk_path(out_dir, c), indices=ranges[c], **res)
                return None, {}
            on_main(write)  # a write error stops every process
        results[c] = res

    from tqdm.auto import tqdm

    t_compile = 0.0
    simulated = 0  # runs simulated, padding included (devices with real runs only)
    t_run0 = time.perf_counter()
    bar = tqdm(total=n_runs, initial=sum(r.size for r, d in zip(ranges, done) if d),
               unit="run", desc=desc, disable=not (progress and main), smoothing=0.05)
    try:
        pending = None  # dispatch chunk k+1 before waiting on chunk k (async dispatch)
        for c in todo:
            out, t_c, n_sim = launch(c)
            t_compile += t_c
            simulated += n_sim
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
                   runs_computed=int(n_new), runs_simulated=int(simulated),
                   runs_per_s=n_new / t_run if t_run > 0 else None,
                   devices=n_dev, processes=jax.process_count(),
                   per_device_batch=per_device_batch(min(chunk, n_runs), n_dev),
                   total_s=time.perf_counter() - t_start)
    return StudyResult(metrics=metrics, complete=complete, n_runs=int(n_runs), config=config,
                       timings=timings, chunks_loaded=int(done.sum()), chunks_run=len(todo),
                       set_aside=set_aside)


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
    if isinstance(save_every, bool) or not isinstance(save_every, int) or save_every < 1:
        raise StudyError(f"save_every must be an integer >= 1, got {save_every!r}")
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size == 0:
        raise StudyError("simulate_runs needs at least one run index")
    batch = validate_batch(build(idx), idx)
    n = idx.size
    size = per_device_batch(n, 1)
    batch, idx = pad(batch, size), np.concatenate([idx, np.repeat(idx[:1], size - n)])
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
