"""Batched studies: Monte Carlo robustness and gain grids, streamed in chunks over devices.

A study is ``n_runs`` closed loops (SPEC §8), each a :class:`~jaxvs.Scenario` that is a pure
function of its run index (keyed sampling, :mod:`jaxvs.uncertainty`). Runs are streamed in
chunks of ``chunk`` scenarios through one compiled ``jit(vmap(simulate))`` whose batch axis
is sharded over every device of ``jax.devices()`` (a 1-D :class:`jax.sharding.Mesh`, axis
``"batch"``; a chunk is padded to a multiple of the device count). Only the summary
:class:`~jaxvs.Metrics` of a run are kept, so memory is bounded by the chunk, not the study.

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
import re
import time
import warnings
from pathlib import Path

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from ._io import _jsonable, write_json, write_npz
from .errors import StudyError
from .rollout import Metrics, describe_status, simulate
from .scenario import Scenario, ScenarioError, scenario_to_dict, validate
from .uncertainty import UncertaintyModel, validate_batch

METRIC_NAMES = tuple(f.name for f in dataclasses.fields(Metrics))
# Metrics whose percentiles the report gives (status and t_fail are reported as failures).
REPORT_METRICS = ("ise", "max_err", "min_clearance", "max_tau", "param_error", "effort",
                  "zone_penalty")
ZONE_MARGIN = 0.01  # m: a run "entered the zone" when min_clearance < obstacle.r - margin
PERCENTILES = (0, 1, 5, 25, 50, 75, 95, 99, 100)


def init_distributed(**kwargs):
    """``jax.distributed.initialize(**kwargs)`` (coordinator address, process count and id;
    on SLURM / cloud TPU they are detected). Call once per process before any JAX work."""
    jax.distributed.initialize(**kwargs)
    return jax.process_index(), jax.process_count()


# --- the engine -----------------------------------------------------------------------------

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


def _pad(batch, size):
    """Pad every leaf's leading axis to ``size`` by repeating run 0 (a valid scenario)."""
    def pad(a):
        a = np.asarray(a)
        extra = size - a.shape[0]
        return np.concatenate([a, np.repeat(a[:1], extra, 0)]) if extra else a
    return jax.tree_util.tree_map(pad, batch)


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


def _check_chunk(chunk):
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

    ``build(indices)`` returns the batched scenario (NumPy leaves, leading axis
    ``len(indices)``) of those runs; it must be a pure function of the indices. Every chunk
    is built and validated before anything is compiled. ``noise_seed``: key seed for pixel
    noise (run ``i`` uses ``fold_in(PRNGKey(noise_seed), i)``); needed only when
    ``pixel_noise > 0``. ``max_chunks``: stop after running this many new chunks
    (interruption for tests). Returns a :class:`StudyResult`.
    """
    _check_chunk(chunk)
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
        noisy |= bool(np.any(np.asarray(b.pixel_noise) > 0))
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
        batch = _pad(build(idx), padded)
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
    def build(indices):
        n = np.size(indices)
        return jax.tree_util.tree_map(
            lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy(), sc)
    return build


def concat_batches(*batches):
    """Concatenate batched scenarios (NumPy leaves) along the run axis."""
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *batches)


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
        batch, idx = _pad(batch, 2), np.repeat(idx, 2)
    if np.any(np.asarray(batch.pixel_noise) > 0):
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


# --- report ---------------------------------------------------------------------------------

def zone_entered(metrics, margin=ZONE_MARGIN):
    """Runs whose end effector went deeper than ``margin`` (m) into the obstacle's r-zone,
    ``min_clearance < obstacle.r - margin`` (bool (n,))."""
    return np.asarray(metrics["min_clearance"]) < np.asarray(metrics["obstacle_r"]) - margin


def summarize(metrics, *, zone_margin=ZONE_MARGIN, percentiles=PERCENTILES) -> dict:
    """Headline figures of a set of runs (``metrics`` as in :class:`StudyResult`).

    Percentiles (and mean) of each metric are over the runs that did not diverge (a diverged
    run's metrics stop at its failure time); divergence is reported as a fraction with its
    reasons, and zone entry (:func:`zone_entered`) over the runs that did not diverge.
    """
    status = np.asarray(metrics["status"])
    ok = status == 0
    n = status.size
    zone = zone_entered(metrics, zone_margin) & ok
    reasons = {}
    for code, count in zip(*np.unique(status[~ok], return_counts=True)):
        reasons[describe_status(code)] = int(count)
    stats = {}
    for k in REPORT_METRICS:
        v = np.asarray(metrics[k], np.float64)[ok]
        stats[k] = ({f"p{p:g}": float(x) for p, x in zip(percentiles, np.percentile(v, percentiles))}
                    | {"mean": float(v.mean())}) if v.size else None
    return {"n_runs": int(n), "n_ok": int(ok.sum()), "n_diverged": int(n - ok.sum()),
            "frac_diverged": float(1 - ok.mean()), "diverged_reasons": reasons,
            "zone_margin_m": float(zone_margin), "n_zone_entered": int(zone.sum()),
            "frac_zone_entered": float(zone.mean()),
            "percentiles_over": "runs that did not diverge", "metrics": stats}


def worst_runs(metrics, k=5, by="ise"):
    """Indices of the ``k`` worst runs: diverged ones first (earliest failure first), then
    by ``by`` (largest first; smallest first for ``min_clearance``)."""
    status = np.asarray(metrics["status"])
    v = np.asarray(metrics[by], np.float64)
    score = -v if by == "min_clearance" else v
    order = np.lexsort((-score, np.where(status != 0, np.asarray(metrics["t_fail"]), np.inf)))
    return order[:k]


def table_csv(columns: dict) -> str:
    """CSV text from ``{column: (n,) values}`` (numbers as ``repr``-exact floats)."""
    names = list(columns)
    cols = [np.asarray(columns[k]) for k in names]
    lines = [",".join(names)]
    for row in zip(*cols):
        lines.append(",".join(_fmt(x) for x in row))
    return "\n".join(lines) + "\n"


def _fmt(x):
    if isinstance(x, (np.integer, int, np.bool_, bool)):
        return str(int(x))
    if isinstance(x, (np.floating, float)):
        return repr(float(x))
    return str(x)


def runs_table(result: StudyResult, batch_fields=None, build=None) -> dict:
    """Columns of a per-run table: run index, metrics, status text, and the values of the
    scenario fields in ``batch_fields`` (dotted names; components as ``name[i]``)."""
    m = result.metrics
    cols = {"run": np.arange(result.n_runs)}
    if batch_fields:
        batch = build(np.arange(result.n_runs))
        from .uncertainty import get_field
        for name in batch_fields:
            v = np.asarray(get_field(batch, name)).reshape(result.n_runs, -1)
            for i in range(v.shape[1]):
                cols[name if v.shape[1] == 1 else f"{name}[{i}]"] = v[:, i]
    cols.update({k: m[k] for k in METRIC_NAMES})
    cols["reason"] = np.array([describe_status(s) for s in m["status"]])
    return cols


# --- Monte Carlo ----------------------------------------------------------------------------

@dataclasses.dataclass
class MonteCarlo:
    """A Monte Carlo study: base scenario, uncertainty model, seed. ``build(indices)`` gives
    the scenarios of runs ``indices`` (run ``i`` sampled from ``fold_in(PRNGKey(seed), i)``)."""

    base: Scenario
    model: UncertaintyModel
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.model, UncertaintyModel):
            self.model = UncertaintyModel(dict(self.model))
        self.model.check_shapes(self.base)
        validate(self.base)

    def build(self, indices):
        return self.model.sample(self.base, jax.random.PRNGKey(self.seed), indices)

    def config(self):
        return {"study": "monte_carlo", "seed": int(self.seed),
                "base": scenario_to_dict(self.base), "uncertainty": self.model.describe()}


def monte_carlo(base: Scenario, model, n_runs, *, seed=0, chunk=256, out_dir=None,
                resume=False, overwrite=False, max_chunks=None, progress=True):
    """Run a Monte Carlo robustness study; returns ``(MonteCarlo, StudyResult)``.

    ``model``: an :class:`~jaxvs.uncertainty.UncertaintyModel` (or its dict). Pixel noise,
    when the base scenario has some, is keyed by run from ``seed + 1``. See
    :func:`run_study` for ``chunk``, ``out_dir``, ``resume``, ``max_chunks``.
    """
    _check_chunk(chunk)
    mc = MonteCarlo(base, model, seed)
    res = run_study(mc.build, n_runs, chunk=chunk, config=mc.config(), out_dir=out_dir,
                    resume=resume, overwrite=overwrite, max_chunks=max_chunks,
                    noise_seed=seed + 1, progress=progress, desc="monte carlo")
    return mc, res


# --- gain grids -----------------------------------------------------------------------------

GAIN_SIZES = {"Lambda": 2, "K": 2, "Gamma": 7, "L": 7, "Mm": 2, "Bb": 2, "Kk": 2,
              "b0": 0, "b1": 0}
_MATRIX = ("Lambda", "K", "Gamma", "L")
_GAIN_RE = re.compile(r"^(?:gains\.)?([A-Za-z]\w*)(?:\[(\d+)\])?$")


def parse_gain_name(name: str):
    """``"K"`` → ``("K", None)``, ``"Kk[1]"`` → ``("Kk", 1)``; raises :class:`StudyError`.

    ``Lambda``, ``K``, ``Gamma``, ``L``: the value times the identity, or ``X[i]`` one
    diagonal entry; ``Mm``, ``Bb``, ``Kk``: both diagonal entries, or ``X[i]`` one; ``b0``,
    ``b1``: the filter scalars (SPEC §4–§7).
    """
    m = _GAIN_RE.match(str(name).strip())
    if not m or m.group(1) not in GAIN_SIZES:
        raise StudyError(f"unknown gain name {name!r}; valid: {', '.join(GAIN_SIZES)} "
                         f"(matrices/vectors also as e.g. 'K[0]', 'Kk[1]')")
    g, i = m.group(1), m.group(2)
    if i is not None:
        i = int(i)
        if GAIN_SIZES[g] == 0:
            raise StudyError(f"gain {g} is a scalar and takes no index, got {name!r}")
        if i >= GAIN_SIZES[g]:
            raise StudyError(f"index {i} out of range for {g} (size {GAIN_SIZES[g]}) in {name!r}")
    return g, i


def set_gain(gains, name, values):
    """``gains`` (leaves with a leading batch axis ``n``) with ``name`` set to ``values``
    (n,); see :func:`parse_gain_name` for the addressing."""
    g, i = parse_gain_name(name)
    v = np.asarray(values, np.float64)
    a = np.array(getattr(gains, g), np.float64)
    if g in _MATRIX:
        if i is None:
            a = v[:, None, None] * np.eye(GAIN_SIZES[g])
        else:
            a[:, i, i] = v
    elif g in ("b0", "b1"):
        a = v.copy()
    elif i is None:
        a = np.repeat(v[:, None], GAIN_SIZES[g], 1)
    else:
        a[:, i] = v
    return gains.replace(**{g: a})


def grid_points(axes: dict, mode="product"):
    """Grid points as ``{axis name: (n_points,)}``. ``mode="product"``: the cartesian
    product of all axes (C order, last axis fastest); ``"one_at_a_time"``: each axis swept
    alone, the others at their base value (NaN in the table)."""
    if not axes:
        raise StudyError("a gain grid needs at least one axis")
    if mode not in ("product", "one_at_a_time"):
        raise StudyError(f"mode must be 'product' or 'one_at_a_time', got {mode!r}")
    targets = {}
    for name, vals in axes.items():
        g, i = parse_gain_name(name)
        for t in ([(g, j) for j in range(max(GAIN_SIZES[g], 1))] if i is None else [(g, i)]):
            if t in targets:
                raise StudyError(f"gain axes {targets[t]!r} and {name!r} set the same entry")
            targets[t] = name
        v = np.asarray(vals, np.float64).reshape(-1)
        if v.size == 0:
            raise StudyError(f"gain axis {name!r} has an empty range")
        if not np.all(np.isfinite(v)):
            raise StudyError(f"gain axis {name!r} has non-finite values: {v}")
    vals = {k: np.asarray(v, np.float64).reshape(-1) for k, v in axes.items()}
    if mode == "product":
        mesh = np.meshgrid(*vals.values(), indexing="ij")
        return {k: m.reshape(-1) for k, m in zip(vals, mesh)}
    n = sum(v.size for v in vals.values())
    out = {k: np.full(n, np.nan) for k in vals}
    start = 0
    for k, v in vals.items():
        out[k][start:start + v.size] = v
        start += v.size
    return out


def parse_range(text: str):
    """Values from ``"a:b:n"`` (linspace), ``"log:a:b:n"`` (logspace, a, b > 0) or
    ``"v1,v2,…"``; raises :class:`StudyError` on an empty or malformed range."""
    s = text.strip()
    try:
        if s.startswith("log:"):
            a, b, n = s[4:].split(":")
            a, b, n = float(a), float(b), int(n)
            if a <= 0 or b <= 0:
                raise StudyError(f"log range needs positive ends, got {text!r}")
            v = np.geomspace(a, b, n) if n > 0 else np.array([])
        elif ":" in s:
            a, b, n = s.split(":")
            v = np.linspace(float(a), float(b), int(n)) if int(n) > 0 else np.array([])
        else:
            v = np.array([float(x) for x in s.split(",") if x.strip()])
    except ValueError as exc:
        raise StudyError(f"cannot parse range {text!r}: use a:b:n, log:a:b:n or v1,v2,...") \
            from exc
    if v.size == 0:
        raise StudyError(f"empty range {text!r}")
    return v


@dataclasses.dataclass
class GainGrid:
    """A gain grid, optionally crossed with a Monte Carlo sample of ``mc_runs`` scenarios at
    every point (the same samples at every point: common random numbers). Run
    ``r = p * runs_per_point + j`` is grid point ``p`` with sample ``j``."""

    base: Scenario
    axes: dict
    mode: str = "product"
    model: UncertaintyModel | None = None
    mc_runs: int = 0
    seed: int = 0

    def __post_init__(self):
        self.points = grid_points(self.axes, self.mode)
        self.n_points = next(iter(self.points.values())).size
        if self.mc_runs < 0 or (self.mc_runs > 0) != (self.model is not None):
            raise StudyError("give both an uncertainty model and mc_runs >= 1, or neither")
        if self.model is not None and not isinstance(self.model, UncertaintyModel):
            self.model = UncertaintyModel(dict(self.model))
        if self.model is not None:
            self.model.check_shapes(self.base)
        validate(self.base)
        # Every grid point (with the base's other fields) must be a valid scenario.
        for p in range(self.n_points):
            try:
                validate(self.base.replace(gains=self._gains(np.array([p]), one=True)))
            except ScenarioError as exc:
                point = {k: float(v[p]) for k, v in self.points.items()}
                raise ScenarioError(f"grid point {p} {point}: {exc}") from exc

    @property
    def runs_per_point(self):
        return max(self.mc_runs, 1)

    @property
    def n_runs(self):
        return self.n_points * self.runs_per_point

    def _gains(self, p, one=False):
        n = p.size
        gains = jax.tree_util.tree_map(
            lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy(),
            self.base.gains)
        for name, v in self.points.items():
            vals = v[p]
            keep = np.isnan(vals)  # one_at_a_time: other axes stay at the base value
            if keep.all():
                continue
            new = set_gain(gains, name, np.where(keep, 0.0, vals))
            gains = jax.tree_util.tree_map(
                lambda a, b: np.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                gains, new)
        return jax.tree_util.tree_map(lambda a: a[0], gains) if one else gains

    def build(self, indices):
        r = np.asarray(indices, np.int64).reshape(-1)
        p, j = np.divmod(r, self.runs_per_point)
        if self.model is None:
            batch = constant_build(self.base)(r)
        else:
            batch = self.model.sample(self.base, jax.random.PRNGKey(self.seed), j)
        return batch.replace(gains=self._gains(p))

    def config(self):
        return {"study": "gain_grid", "seed": int(self.seed), "mode": self.mode,
                "axes": {k: np.asarray(v, np.float64).tolist() for k, v in self.axes.items()},
                "mc_runs": int(self.mc_runs), "base": scenario_to_dict(self.base),
                "uncertainty": None if self.model is None else self.model.describe()}


def gain_grid(base: Scenario, axes: dict, *, mode="product", model=None, mc_runs=0, seed=0,
              chunk=256, out_dir=None, resume=False, overwrite=False, max_chunks=None,
              progress=True):
    """Run a gain grid (``axes``: ``{gain name: values}``, see :func:`parse_gain_name`),
    optionally crossed with ``mc_runs`` Monte Carlo samples of ``model`` per point; returns
    ``(GainGrid, StudyResult)``. All points are validated before anything is compiled."""
    _check_chunk(chunk)
    grid = GainGrid(base, dict(axes), mode, model, mc_runs, seed)
    res = run_study(grid.build, grid.n_runs, chunk=chunk, config=grid.config(),
                    out_dir=out_dir, resume=resume, overwrite=overwrite,
                    max_chunks=max_chunks, noise_seed=seed + 1, progress=progress,
                    desc="gain grid")
    return grid, res


def step_check(study, runs, *, factor=4, chunk=256, progress=False):
    """Re-run runs ``runs`` of a :class:`MonteCarlo` or :class:`GainGrid` study with the step
    ``dt / factor`` (same samples, same gains).

    A fixed RK4 step can be too coarse for stiff runs (large ``Lambda`` or ``K``, or a large
    start-up error, make the adaptation and joint loops fast): a run that diverges at ``dt``
    but not at ``dt / factor``, or whose metrics move, is limited by the integrator, not the
    controller. Returns the metrics ``{name: (len(runs),)}`` (``None`` for no runs).
    """
    if not isinstance(factor, int) or factor < 2:
        raise StudyError(f"factor must be an integer >= 2, got {factor!r}")
    runs = np.asarray(runs, np.int64).reshape(-1)
    if runs.size == 0:
        return None
    fine = dataclasses.replace(study, base=study.base.replace(dt=study.base.dt / factor))
    res = run_study(lambda idx: fine.build(runs[np.asarray(idx)]), runs.size, chunk=chunk,
                    config={"step_check": factor}, noise_seed=study.seed + 1,
                    progress=progress, desc=f"step check dt/{factor}")
    return res.metrics


def grid_table(grid: GainGrid, result: StudyResult, *, zone_margin=ZONE_MARGIN) -> dict:
    """One row per grid point: axis values, run counts, fractions diverged / zone entered,
    and per metric the mean and the worst value over the point's non-diverged runs (NaN
    when all diverged). Columns ``{name: (n_points,)}``."""
    m = result.metrics
    shape = (grid.n_points, grid.runs_per_point)
    status = m["status"].reshape(shape)
    ok = status == 0
    zone = (zone_entered(m, zone_margin).reshape(shape)) & ok
    cols = {"point": np.arange(grid.n_points), **grid.points,
            "n_runs": np.full(grid.n_points, grid.runs_per_point),
            "frac_diverged": 1.0 - ok.mean(1), "frac_zone_entered": zone.mean(1)}
    for k in REPORT_METRICS:
        v = np.where(ok, m[k].reshape(shape).astype(np.float64), np.nan)
        with warnings.catch_warnings():  # all-NaN rows (every run diverged) give NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            cols[f"mean_{k}"] = np.nanmean(v, 1)
            cols[f"worst_{k}"] = np.nanmin(v, 1) if k == "min_clearance" else np.nanmax(v, 1)
    reasons = [describe_status(int(np.bitwise_or.reduce(s))) for s in status]
    cols["reasons"] = np.array(reasons)
    return cols


BEST_CRITERION = "lowest mean ISE among points with no diverged run and no zone entry"


def best_point(table: dict, metric="ise", statistic="mean"):
    """The grid point minimising ``{statistic}_{metric}`` among points where no run diverged
    and none entered the zone; ``None`` when no point qualifies. Returns a dict row."""
    col = table[f"{statistic}_{metric}"]
    eligible = (table["frac_diverged"] == 0) & (table["frac_zone_entered"] == 0)
    if not eligible.any():
        return None
    p = int(np.flatnonzero(eligible)[np.argmin(col[eligible])])
    return {k: (v[p].item() if hasattr(v[p], "item") else v[p]) for k, v in table.items()}
