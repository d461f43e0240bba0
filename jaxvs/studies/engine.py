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
kind and jaxlib (``numerics``) and the jaxvs version and SHA-256 of its source (``code``,
:func:`jaxvs._io.code_identity`), and a resume refuses to mix them.

Chunks are built and validated as they come up (sampling streamed with the simulation): a
study of any size starts at once and holds one chunk's scenarios at a time.

With ``out_dir`` (a folder of its own, locked while the study runs: a second writer is
refused, naming the holder; :func:`jaxvs._io.acquire_lock`), each finished chunk is written
atomically to ``out_dir/chunks/`` (npz) next to ``out_dir/study_config.json``, with the
SHA-256 checksum of the study config and of its own contents; ``resume=True`` loads the
finished chunks (after checking that the saved config equals the current one) and runs only
the rest, so an interrupted study (Ctrl-C, crash, ``max_chunks``) completes to the same
result as an uninterrupted one. A chunk file that cannot be read, does not hold its runs or
fails its checksums (values changed after it was written, another study's chunk) is set
aside (renamed ``*.corrupt``, never deleted) with a :class:`StudyWarning` naming it, and its
runs are computed again.

Multi-process (``jax.distributed``): call :func:`init_distributed` first in every process and
make the same calls in every process. ``jax.devices()`` is then the global device list; each
process builds the whole chunk (cheap and deterministic), runs the slices of its own devices,
and the slices are gathered on every process (``multihost_utils.process_allgather``). Process
0 alone reads and writes files and shows progress; what it finds (resume state, a file error)
is broadcast (:func:`on_main`), so an error stops every process with the same message. A lost
process stops the others within seconds with one message (:mod:`jaxvs.studies.watchdog`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import re
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import SingleDeviceSharding

from .._checks import CHUNK_MAX, RUNS_MAX, is_integer
from .._io import (_jsonable, acquire_lock, check_out_dir, code_identity, describe_code,
                   mark_folder, release_lock, write_json, write_npz)
from ..sim.batch import broadcast, pad, take, validate_batch
from ..errors import StudyError, StudyWarning
from ..sim.rollout import METRIC_NAMES
from ..sim.rollout import simulate
from ..sim.scenario import Scenario
from . import watchdog
from .watchdog import collective

# Runs per device are padded to a multiple of LANE. On XLA:CPU (256-bit vectors: 8 float32
# or 4 float64 lanes) a per-device batch that is not a multiple of 8 rounds some runs
# differently (the vector loop's remainder, measured for sizes 9, 10 and 12); multiples of 8
# gave bitwise equal runs for every size and lane position tried (docs/bad_inputs.md).
LANE = 8


def init_distributed(timeout=None, **kwargs):
    """``jax.distributed.initialize(**kwargs)`` (coordinator address, process count and id;
    on SLURM / cloud TPU they are detected) before any JAX work, and this process's watchdog
    of lost processes (:mod:`jaxvs.studies.watchdog`); returns ``(process index, process
    count)``. Once started, a second call only checks ``num_processes`` and ``process_id``
    against the running setup (so that several studies can run in one process).

    While it waits for every process to connect, each process says on stderr what it waits
    for (coordinator address, process id, number of processes); after ``timeout`` seconds
    (default: the environment variable ``JAXVS_DISTRIBUTED_TIMEOUT``, else 300 s; the
    scripts' ``--distributed-timeout``) it gives up with one message and ends (exit 1)
    (:func:`jaxvs.studies.watchdog.start_deadline`)."""
    kwargs = {k: int(v) if is_integer(v) else v for k, v in kwargs.items()}  # np.int64 too
    if jax.distributed.is_initialized():
        now = {"num_processes": jax.process_count(), "process_id": jax.process_index()}
        bad = {k: v for k, v in kwargs.items() if k in now and v is not None and v != now[k]}
        if bad:
            raise StudyError(f"jax.distributed already runs with {now}, not {bad}")
    else:
        timeout = watchdog.start_timeout(timeout)
        # jaxlib's own limit ends the process with a fatal error: ours speaks first
        kwargs.setdefault("initialization_timeout",
                          int(math.ceil(timeout)) + watchdog.JAX_TIMEOUT_MARGIN_S)
        coordinator = (kwargs.get("coordinator_address")
                       or os.environ.get("JAX_COORDINATOR_ADDRESS"))
        with watchdog.start_deadline(coordinator, kwargs.get("process_id"),
                                     kwargs.get("num_processes"), timeout):
            jax.distributed.initialize(**kwargs)
    watchdog.ensure_started()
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

    def to_xarray(self, study=None, failures=None):
        """The runs as an ``xarray.Dataset`` laid out by the study (a Monte Carlo: dimension
        ``run``, the sampled values as coordinates; a grid: one dimension per axis, and
        ``sample``); ``study`` (the study returned with this result) draws the sampled values
        again, ``failures`` (:func:`~jaxvs.studies.check_failures`) adds the failure
        classes. Needs the ``xarray`` extra: :func:`jaxvs.studies.labelled.to_xarray`."""
        from .labelled import to_xarray

        return to_xarray(self, study, failures)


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
    watchdog.ensure_started()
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
    n = int(collective(multihost_utils.broadcast_one_to_all,
                       np.array([len(data)], np.int32))[0])
    size = 1 << max(10, (n - 1).bit_length())  # few distinct shapes: few compiled broadcasts
    raw = np.zeros(size, np.uint8)
    if main:
        raw[:n] = np.frombuffer(data, np.uint8)
    raw = np.asarray(collective(multihost_utils.broadcast_one_to_all, raw), np.uint8)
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
    if not is_integer(chunk) or chunk < 1:
        raise StudyError(f"chunk (runs per chunk) must be an integer >= 1, got {chunk!r}")
    if chunk > CHUNK_MAX:
        raise StudyError(f"chunk (runs per chunk) must be at most {CHUNK_MAX}, got {chunk}")


def _chunk_path(out_dir, c):
    return Path(out_dir) / "chunks" / f"chunk_{c:06d}.npz"


_CHUNK_NAME = re.compile(r"chunk_(\d{6,})\.npz")


def config_checksum(config) -> str:
    """SHA-256 (hex) of a study config as it is saved (canonical JSON: sorted keys, no
    spaces); every chunk file records it."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def chunk_checksum(config_sum, arrays) -> str:
    """SHA-256 (hex) of a chunk's arrays (``{name: array}``: each name, dtype, shape and the
    bytes, in name order) after the config checksum ``config_sum``."""
    h = hashlib.sha256(config_sum.encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"\0{k}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _write_chunk(path, idx, res, config_sum):
    """A chunk file: ``indices``, the metrics, ``config_checksum`` (the study's) and
    ``checksum`` (of the rest, :func:`chunk_checksum`)."""
    arrays = {"indices": idx, **res}
    if os.path.islink(path.parent):  # (refused when the study started: no link is followed)
        raise OSError(f"{path.parent} is a symbolic link; jaxvs writes no chunk file through "
                      f"a link: replace it by the folder itself")
    write_npz(path, **arrays, config_checksum=np.array(config_sum),
              checksum=np.array(chunk_checksum(config_sum, arrays)))


def _read_chunk(path, idx, config_sum):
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
    if not np.array_equal(res["indices"], idx):
        raise ValueError(f"does not hold runs {idx[0]}-{idx[-1]}")
    if "checksum" not in res or "config_checksum" not in res:
        raise ValueError("carries no checksum (written before chunk files had one), so its "
                         "values cannot be checked")
    stored, cfg = str(res.pop("checksum")), str(res.pop("config_checksum"))
    if cfg != config_sum:
        raise ValueError("belongs to another study: its config checksum is not that of "
                         "study_config.json")
    bad = sorted(k for k, v in res.items() if v.shape != idx.shape)
    if bad:
        raise ValueError(f"{', '.join(bad)} not of shape {idx.shape}")
    if chunk_checksum(config_sum, res) != stored:
        raise ValueError("its values do not match its checksum (the file was changed after "
                         "it was written)")
    del res["indices"]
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


def saved_config(config, n_runs, chunk):
    """The config a study saves as ``study_config.json`` (and compares on resume):
    ``config`` with ``n_runs``, ``chunk``, :func:`numerics` and ``code`` (the jaxvs version
    and the SHA-256 of its source, :func:`jaxvs._io.code_identity`), as JSON stores it."""
    return _jsonable({**(config or {}), "n_runs": n_runs, "chunk": chunk,
                      "numerics": numerics(), "code": code_identity()})


def _chunk_entries(out_dir):
    """The entries ``chunks/chunk_NNNNNN.npz`` of ``out_dir`` (sorted); raises
    :class:`StudyError` when ``chunks`` is not a folder (a file, a link) or an entry is not
    a regular file (a folder, a link): jaxvs reads, moves and deletes only its own chunk
    files, and nothing has been touched."""
    chunks = Path(out_dir) / "chunks"
    if not os.path.lexists(chunks):
        return []
    if chunks.is_symlink() or not chunks.is_dir():
        kind = "a symbolic link" if chunks.is_symlink() else "not a folder"
        raise StudyError(f"{out_dir}: {chunks} is {kind}; jaxvs keeps its chunk files in a "
                         f"folder chunks/ of its own: move it away, or give another --out "
                         f"(nothing was changed)")
    existing = sorted(p for p in chunks.iterdir() if _CHUNK_NAME.fullmatch(p.name))
    for p in existing:
        if p.is_symlink() or not p.is_file():
            kind = ("a symbolic link" if p.is_symlink() else
                    "a folder" if p.is_dir() else "not a regular file")
            raise StudyError(f"{out_dir}: {p} is {kind}, not a chunk file; jaxvs reads, "
                             f"moves and deletes only the chunk files it wrote: move it out "
                             f"of {chunks}, or give another --out (nothing was changed)")
    return existing


def _embedded_config_sums(existing):
    """``{path: the config checksum a chunk file records}`` of the readable chunk files."""
    sums = {}
    for p in existing:
        try:
            with np.load(p, allow_pickle=False) as z:
                if "config_checksum" in z.files:
                    sums[p] = str(z["config_checksum"])
        except Exception:  # noqa: BLE001 (unreadable: set aside on resume, if it comes to it)
            continue
    return sums


def _resume_refused(out_dir, saved, config):
    """The message of a resume whose saved config differs from ``config``."""
    diff = _config_diff(saved, config)
    codes = (describe_code(saved.get("code")), describe_code(config.get("code")))
    if diff == ["code"]:
        return (f"cannot resume in {out_dir}: its chunks were computed by {codes[0]}, this is "
                f"{codes[1]}; a study is never continued by other code (its runs would mix "
                f"two versions): rerun with --overwrite (overwrite=True) to start over, give "
                f"another --out, or resume with the code that made it")
    if "code" in diff:
        return (f"cannot resume in {out_dir}: the saved study config differs in {diff} (its "
                f"chunks were computed by {codes[0]}, this is {codes[1]}: a study is never "
                f"continued by other code); rerun with --overwrite (overwrite=True) to start "
                f"over, or give another --out")
    hint = (" (the results were computed with other numerics: platform, device kind or "
            "jaxlib; mixing them would not be bitwise reproducible)"
            if diff == ["numerics"] else "")
    return (f"cannot resume in {out_dir}: the saved study config differs in {diff}{hint}; "
            f"use the same settings or another --out")


def check_saved_study(out_dir, config, *, resume=False, overwrite=False):
    """What the folder ``out_dir`` holds, checked against a study of ``config``
    (:func:`saved_config`) before anything runs; raises :class:`StudyError`: a ``chunks``
    entry that is not a regular file; with ``resume`` a ``study_config.json`` that differs
    (named keys; another jaxvs version or source named with both), or one that is
    unreadable or missing while no chunk file records this study's config checksum; without
    ``resume`` or ``overwrite`` chunk files of an earlier study. Returns ``(the chunk files,
    whether they are resumed, why study_config.json is written again or None)``: an
    unreadable or missing ``study_config.json`` is rebuilt from ``config`` when chunk files
    record its checksum (they were made by this very config)."""
    out_dir = Path(out_dir)
    cfg_path = out_dir / "study_config.json"
    existing = _chunk_entries(out_dir)
    if resume and (cfg_path.exists() or existing):
        problem = None
        if not cfg_path.exists():
            problem = "there is no study_config.json"
        else:
            try:
                saved = json.loads(cfg_path.read_text())
            except (OSError, ValueError) as exc:
                problem = f"{cfg_path} is unreadable ({exc})"
            else:
                if not isinstance(saved, dict):
                    problem = f"{cfg_path} holds no study config (a JSON {type(saved).__name__})"
        if problem is None:
            if saved != config:
                raise StudyError(_resume_refused(out_dir, saved, config))
            return existing, True, None
        sums = _embedded_config_sums(existing)
        mine = sum(v == config_checksum(config) for v in sums.values())
        if mine:
            return existing, True, (f"{problem}; the config checksum recorded in {mine} of "
                                    f"its {len(existing)} chunk files is this study's, so "
                                    f"they were made by this very config: writing "
                                    f"study_config.json again from it")
        raise StudyError(f"cannot resume in {out_dir}: {problem}, and none of its "
                         f"{len(existing)} chunk files records the checksum of this study's "
                         f"config ({len(sums)} readable), so they cannot be matched to this "
                         f"study: rerun with the very options (and jaxvs) that made them, "
                         f"which rebuilds study_config.json from them; or --overwrite to "
                         f"start over; or use another --out")
    if existing and not overwrite:
        raise StudyError(f"{out_dir} already holds {len(existing)} chunk files of a "
                         f"study; pass resume=True (--resume) to continue it or "
                         f"overwrite=True (--overwrite) to start over")
    return existing, False, None


def _delete_chunks(out_dir, existing):
    """``--overwrite``: delete the chunk files ``existing`` (regular files, checked by
    :func:`_chunk_entries`) and say so; a deletion that fails raises :class:`StudyError`
    saying how many were deleted."""
    for k, p in enumerate(existing):
        try:
            p.unlink()
        except OSError as exc:
            raise StudyError(f"overwrite (--overwrite) in {out_dir}: deleted {k} of the "
                             f"{len(existing)} chunk files of the earlier study, then could "
                             f"not delete {p.name} ({exc.strerror or exc}); the earlier study "
                             f"is no longer whole: fix this and rerun with --overwrite") from exc
    if existing:
        warnings.warn(f"overwrite (--overwrite): deleted the {len(existing)} chunk files of "
                      f"the earlier study in {out_dir / 'chunks'}", StudyWarning, stacklevel=5)


def _prepare_out_dir(out_dir, config, n_runs, chunk, resume, overwrite, held):
    """Process 0: check, lock and mark the folder (the lock's key is appended to ``held``),
    write or check ``study_config.json`` (:func:`check_saved_study`), load the finished
    chunks. Returns ``(info, arrays)``: ``info = {"done": [chunk, ...], "set_aside":
    [...]}`` and ``arrays = {"<chunk>/<metric>": values}``."""
    out_dir = check_out_dir(out_dir, "out_dir")
    held.append(acquire_lock(out_dir, "out_dir", take_over=resume or overwrite))
    mark_folder(out_dir, "out_dir")
    cfg_path = out_dir / "study_config.json"
    existing, resumed, rebuilt = check_saved_study(out_dir, config, resume=resume,
                                                   overwrite=overwrite)
    if rebuilt:
        warnings.warn(f"resume in {out_dir}: {rebuilt}", StudyWarning, stacklevel=4)
    done, set_aside, arrays = [], [], {}
    n_chunks = -(-n_runs // chunk)
    if resumed:
        config_sum = config_checksum(config)
        for path in existing:
            c = int(_CHUNK_NAME.fullmatch(path.name).group(1))
            idx = np.arange(c * chunk, min((c + 1) * chunk, n_runs))
            try:
                if c >= n_chunks:
                    raise ValueError(f"is not a chunk of this study (it has {n_chunks})")
                res = _read_chunk(path, idx, config_sum)
            except ValueError as exc:
                moved = _set_aside(path)
                runs = [int(idx[0]), int(idx[-1])] if idx.size else None
                note = {"file": str(path), "moved_to": str(moved), "reason": str(exc),
                        "runs": runs}
                set_aside.append(note)
                again = (f"computing its runs {idx[0]}-{idx[-1]} again" if idx.size
                         else "it holds no run of this study")
                warnings.warn(f"chunk file {path} cannot be used ({exc}); moved it to "
                              f"{moved.name} and {again}", StudyWarning, stacklevel=4)
                continue
            done.append(c)
            arrays.update({f"{c}/{k}": v for k, v in res.items()})
    else:
        _delete_chunks(out_dir, existing)
    write_json(cfg_path, config)
    return {"done": done, "set_aside": set_aside}, arrays


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _has_noise(batch):
    """(n,) whether each run of a batch draws pixel noise."""
    return np.asarray(batch.sensor.pixel_noise) > 0


def run_study(build, n_runs, *, chunk=256, config=None, out_dir=None, resume=False,
              overwrite=False, max_chunks=None, noise_seed=None, noise_index=None,
              noisy=None, progress=True, desc="runs") -> StudyResult:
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

    Returns:
      A :class:`StudyResult` with the metrics of every run (``None`` while incomplete).
    """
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
    n_runs, chunk = int(n_runs), int(chunk)
    if noise_index is not None:
        noise_index = np.asarray(noise_index)
        if noise_index.shape != (n_runs,) or not np.issubdtype(noise_index.dtype, np.integer):
            raise StudyError(f"noise_index must be {n_runs} integers (one per run), got shape "
                             f"{noise_index.shape} of {noise_index.dtype}")
    t_start = time.perf_counter()
    devices, local = _slots()
    n_dev = len(devices)
    n_chunks = -(-n_runs // chunk)

    def runs_of(c):
        return np.arange(c * chunk, min((c + 1) * chunk, n_runs))

    t_validate = [0.0]
    why = "noisy=False" if noisy is False else "its first chunk has none"

    def prepared(c):
        """Chunk ``c`` built and validated (a bad sample names its run and field)."""
        t0 = time.perf_counter()
        idx = runs_of(c)
        batch = validate_batch(build(idx), idx)
        loud = _has_noise(batch)
        if not noisy and loud.any():
            raise StudyError(f"run {int(idx[np.argmax(loud)])}: sensor.pixel_noise > 0 in a "
                             f"study set up without pixel noise ({why}); pass noisy=True "
                             f"(and a noise_seed)")
        t_validate[0] += time.perf_counter() - t0
        return batch

    first = None  # the first chunk decides whether runs draw noise, unless the caller says
    if noisy is None:
        noisy = True
        first = prepared(0)
        noisy = bool(_has_noise(first).any())
    if noisy and noise_seed is None:
        raise StudyError("pixel_noise > 0 needs a noise_seed")

    # As write_json stores it, so that a saved config compares equal on resume.
    config = saved_config(config, n_runs, chunk)
    config_sum = config_checksum(config)
    main = jax.process_index() == 0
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
            info, arrays = on_main(lambda: _prepare_out_dir(out_dir, config, n_runs, chunk,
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
        base_key = jax.random.PRNGKey(int(noise_seed)) if noisy else None
        n_done = int(np.minimum(chunk, n_runs - np.flatnonzero(done) * chunk).sum())
        res_run = _stream(todo, first, prepared, runs_of, local, n_dev, noisy, noise_index,
                          base_key, out_dir, config_sum, store, progress and main, desc,
                          n_runs, n_done)
    finally:
        for key in held:
            release_lock(key)
        watchdog.set_out(named)
    t_compile, t_run, simulated = res_run

    complete = bool(done.all())
    n_new = int(np.minimum(chunk, n_runs - todo * chunk).sum())
    timings = dict(validate_s=t_validate[0], compile_s=t_compile, run_s=t_run,
                   runs_computed=int(n_new), runs_simulated=int(simulated),
                   runs_per_s=n_new / t_run if t_run > 0 else None,
                   devices=n_dev, processes=jax.process_count(),
                   per_device_batch=per_device_batch(min(chunk, n_runs), n_dev),
                   total_s=time.perf_counter() - t_start)
    return StudyResult(metrics=metrics if complete else None, complete=complete,
                       n_runs=n_runs, config=config, timings=timings, chunks_loaded=n_loaded,
                       chunks_run=len(todo), set_aside=set_aside)


def _stream(todo, first, prepared, runs_of, local, n_dev, noisy, noise_index, base_key,
            out_dir, config_sum, store, show, desc, n_runs, n_done):
    """Run the chunks ``todo`` in order, each launched (asynchronously) before the previous
    one is collected; returns ``(compile s, run s, runs simulated)``."""

    def launch(c, batch):
        idx = runs_of(c)
        per = per_device_batch(idx.size, n_dev)
        batch = pad(batch, per * n_dev)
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
            m = collective(multihost_utils.process_allgather, m, tiled=True)
        idx = runs_of(c)
        res = {k: np.asarray(getattr(m, k))[:idx.size] for k in METRIC_NAMES}
        res["obstacle_r"] = r
        if out_dir is not None:
            def write():
                _write_chunk(_chunk_path(out_dir, c), idx, res, config_sum)
                return None, {}
            on_main(write)  # a write error stops every process
        store(c, res)
        bar.update(idx.size)

    from .._progress import bar as progress_bar

    t_compile = 0.0
    simulated = 0  # runs simulated, padding included (devices with real runs only)
    t_run0 = time.perf_counter()
    bar = progress_bar(total=n_runs, initial=n_done, unit="run", desc=desc, show=show,
                       smoothing=0.05)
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
            out, t_c, n_sim = launch(c, batch)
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
