"""Which uncertainty matters: global (Sobol') and local (exact gradient) sensitivities of the
study metrics, and the quantities that separate failed from healthy runs.

Quantities are the dimensions of an :class:`~jaxvs.studies.uncertainty.UncertaintyModel`: one per
scalar component of every sampled field (``"plant.m1"``, ``"q0[0]"``, …,
:meth:`~jaxvs.studies.uncertainty.UncertaintyModel.dimension_labels`), in the shapes of the
base scenario: on a planar n-link arm (docs/model.md §14) ``"plant.m[2]"``, ``"q0[2]"``,
``"theta_hat0[8]"``.

* **Global**: :func:`sobol_indices` wraps ``scipy.stats.sobol_indices`` (Saltelli 2010
  estimator of first-order ``S1`` and total ``ST`` indices on scipy's scrambled Sobol' A/B
  matrices, ``n (d + 2)`` evaluations) and its BCa bootstrap for confidence intervals; it
  takes any ``func`` of points of the unit hypercube. :func:`sobol_study` gives it a ``func``
  that maps the points through the model's distributions
  (:meth:`~jaxvs.studies.uncertainty.UncertaintyModel.from_unit`) and runs the whole sample
  matrix of each call through the study engine (:func:`~jaxvs.studies.run_study`: chunked, sharded,
  vmapped). The estimator needs a deterministic function of independent inputs: the model's
  start conditioning (``start_margin``) is kept by redrawing ``q0`` from the point's own
  ``q0`` uniforms (:func:`sobol_study`). Diverged runs have no meaningful metrics (they stop
  accumulating at the failure): a failed run takes the worst end of the range of the healthy
  runs of the first call (matrix A), so that a failure counts as the worst outcome seen
  there, and ``failed`` (0/1) is a metric of its own. Healthy values are kept as they are,
  also outside that range (before, every value was clipped to it, also where no run
  failed); the ``log_X`` outputs carry less of a metric's variance in one extreme run.
  Pixel noise is drawn afresh for every evaluation (independent seeds for A, B and AB), so
  ``S1`` stays unbiased and ``ST`` is too high by at most the noise share of the variance,
  which is measured (A re-run with other noise) and reported.
* **Local**: :func:`local_sensitivities` takes per-run Jacobians of every metric with respect
  to every quantity in one batched call (``jax.jacfwd`` through :func:`jaxvs.simulate` with
  the quantities as the differentiated inputs, ``vmap`` over runs, ``shard_map`` over
  devices, in chunks) on the model's Monte Carlo sample (its design and start conditioning,
  as :class:`~jaxvs.studies.MonteCarlo` samples it); :meth:`LocalSensitivities.importance`
  aggregates ``mean |d metric / d x| · std(x)`` over the healthy runs (diverged runs and
  non-finite derivatives are masked). :func:`compare_rankings` checks the local ranking
  against the Sobol' total indices (Spearman rank correlation).
* **Failures**: :func:`failure_drivers` ranks the quantities by the two-sample
  Kolmogorov–Smirnov statistic between failed and healthy runs (``scipy.stats.ks_2samp``).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._memory import ensure_room
from ..sim.batch import pad, take, validate_batch
from ..errors import StudyError
from ..sim.rollout import simulate
from ..sim.scenario import Scenario, validate
from ..studies.uncertainty import UncertaintyModel, get_value, set_value
from ..model.workspace import start_clearance
from .._checks import RUNS_MAX, is_integer
from ..studies.engine import check_chunk, run_study
from ..studies.monte_carlo import MonteCarlo, check_base, check_seed
from .drivers import failure_drivers  # noqa: F401 (re-exported: the third analysis)

# Continuous metrics of a run (jaxvs.Metrics) used by the analyses; "failed" is status != 0.
GRADIENT_METRICS = ("ise", "effort", "zone_penalty", "max_err", "min_clearance", "max_tau",
                    "param_error")
# log_X: the logarithm of the metric X (failed runs at the worst end), from the same runs:
# one extreme run carries less of its variance.
LOG_METRICS = ("log_ise", "log_max_err")
SOBOL_METRICS = GRADIENT_METRICS + ("failed",) + LOG_METRICS
LOWER_IS_WORSE = ("min_clearance",)  # the worst value of these is the smallest
CONFIDENCE = 0.95
N_RESAMPLES = 999


# ----------------------------------------------------------------------------- global

@dataclasses.dataclass
class SobolIndices:
    """First-order and total Sobol' indices of ``outputs`` (s) with respect to ``inputs``
    (d): arrays (s, d), with BCa bootstrap intervals at ``confidence`` (``*_low``,
    ``*_high``); ``n`` base samples, ``n * (d + 2)`` evaluations."""

    outputs: list
    inputs: list
    first_order: np.ndarray
    total_order: np.ndarray
    first_low: np.ndarray
    first_high: np.ndarray
    total_low: np.ndarray
    total_high: np.ndarray
    n: int
    confidence: float
    n_resamples: int
    seed: int

    @property
    def n_evaluations(self):
        return self.n * (len(self.inputs) + 2)

    def table(self):
        """``{output: {input: {"S1", "S1_ci", "ST", "ST_ci"}}}`` (floats; an interval is
        None where the bootstrap could not give one, e.g. for a constant output)."""
        return {o: {q: {"S1": float(self.first_order[i, j]),
                        "S1_ci": _interval(self.first_low[i, j], self.first_high[i, j]),
                        "ST": float(self.total_order[i, j]),
                        "ST_ci": _interval(self.total_low[i, j], self.total_high[i, j])}
                    for j, q in enumerate(self.inputs)}
                for i, o in enumerate(self.outputs)}

    def ranking(self, output, by="ST"):
        """Inputs sorted by their total (``"ST"``) or first-order (``"S1"``) index."""
        i = self.outputs.index(output)
        v = (self.total_order if by == "ST" else self.first_order)[i]
        return [self.inputs[j] for j in np.argsort(-v, kind="stable")]


def _interval(lo, hi):
    return [float(lo), float(hi)] if np.isfinite(lo) and np.isfinite(hi) else None


def _scipy_rng_kwarg(fn, rng):
    """``rng=`` (SciPy >= 1.15) or ``random_state=`` (SciPy 1.11–1.14)."""
    return {"rng" if "rng" in inspect.signature(fn).parameters else "random_state": rng}


def sobol_indices(func, d, n, *, seed=0, confidence=CONFIDENCE, n_resamples=N_RESAMPLES,
                  outputs=None, inputs=None) -> SobolIndices:
    """Sobol' indices of ``func`` over the unit hypercube ``[0, 1]^d``.

    ``scipy.stats.sobol_indices`` (Saltelli 2010) with every input uniform on [0, 1] draws
    the A and B matrices (scrambled Sobol', seeded by ``seed``) and the d AB matrices and
    calls ``func`` on each (three calls: A, B, then all AB pages together); intervals are its
    BCa bootstrap (``n_resamples`` resamples of the n rows; the resampling is seeded by
    ``seed`` too, leaving NumPy's global random state as it was).

    Args:
      func: ``func(u) -> y`` with ``u`` (d, m) points of the unit hypercube and ``y`` (s, m)
        (or (m,)) outputs; map ``u`` through the input distributions inside.
      d: number of inputs.
      n: base sample size, a power of two (>= 2).
      outputs, inputs: names (default ``y0 …``, ``x0 …``).
    """
    from scipy import stats

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2 or n & (n - 1):
        raise StudyError(f"n (Sobol' base samples) must be a power of two >= 2, got {n!r}")
    if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1:
        raise StudyError(f"d (number of inputs) must be an integer >= 1, got {d!r}")
    if not 0 < confidence < 1:
        raise StudyError(f"confidence must lie in (0, 1), got {confidence!r}")
    res = stats.sobol_indices(func=func, n=int(n), dists=[stats.uniform()] * int(d),
                              **_scipy_rng_kwarg(stats.sobol_indices,
                                                 np.random.default_rng(seed)))
    state = np.random.get_state()
    try:  # SobolResult.bootstrap draws from NumPy's global RandomState
        np.random.seed(np.random.SeedSequence([int(seed), 1]).generate_state(1)[0])
        with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
            # A constant output (no variance) has no BCa interval: NaN, reported as None.
            warnings.simplefilter("ignore", getattr(stats, "DegenerateDataWarning", Warning))
            boot = res.bootstrap(confidence_level=confidence, n_resamples=n_resamples)
    finally:
        np.random.set_state(state)
    s1, st = np.atleast_2d(res.first_order), np.atleast_2d(res.total_order)
    ci = lambda r: [np.atleast_2d(np.asarray(v, float)) for v in  # noqa: E731
                    (r.confidence_interval.low, r.confidence_interval.high)]
    s1_lo, s1_hi = ci(boot.first_order)
    st_lo, st_hi = ci(boot.total_order)
    outputs = list(outputs) if outputs is not None else [f"y{i}" for i in range(s1.shape[0])]
    inputs = list(inputs) if inputs is not None else [f"x{j}" for j in range(d)]
    return SobolIndices(outputs=outputs, inputs=inputs, first_order=s1, total_order=st,
                        first_low=s1_lo, first_high=s1_hi, total_low=st_lo, total_high=st_hi,
                        n=int(n), confidence=float(confidence), n_resamples=int(n_resamples),
                        seed=int(seed))


@dataclasses.dataclass
class SobolStudy:
    """A Sobol' study of the simulator: the indices; per call (A, B, AB) the number of runs
    and of failed runs; ``bounds``: ``{metric: [low, high]}``, the range of the healthy runs
    of matrix A, whose worst end a failed run takes (:func:`censor`); ``outside``: ``{metric:
    healthy values outside that range}`` (kept as they are); ``censored``: ``{metric: healthy
    values changed}`` (a ``log_`` metric's values <= 0); ``dropped``: metrics left
    out (not finite on healthy runs); ``noise_share``: fraction of each metric's variance
    from pixel noise (None without noise); ``conditioned``: whether starts were kept outside
    the zone; ``samples``: ``(x (m, D) quantities as run, start clearance (m,), metrics
    {name: (m,)})`` of A and B, independent draws (for :func:`failure_drivers`)."""

    indices: SobolIndices
    calls: list
    bounds: dict
    outside: dict
    censored: dict
    dropped: dict
    noise_share: dict | None
    conditioned: bool
    samples: tuple
    timings: dict


def _outputs(metrics, names):
    """Rows (s, m) of the metrics ``names`` (``failed`` = status != 0; ``log_X``: X, the
    logarithm is taken after :func:`censor`) of a study."""
    failed = np.asarray(metrics["status"]) != 0
    return np.stack([failed.astype(np.float64) if k == "failed"
                     else np.asarray(metrics[k.removeprefix("log_")], np.float64)
                     for k in names])


def censor(y, failed, name, bounds):
    """One metric's values ``y`` (m,) as the Sobol' estimator takes them: a failed run (or a
    non-finite value) takes the worst end of ``bounds`` (the range of matrix A's healthy
    runs: the highest, the lowest for :data:`LOWER_IS_WORSE`), a healthy value is kept as it
    is, also outside that range; for a ``log_`` metric, the logarithm, a healthy value <= 0
    (no logarithm) taking the lower end. Returns ``(values, healthy values outside bounds,
    healthy values changed)``."""
    lo, hi = bounds
    worst = lo if name in LOWER_IS_WORSE else hi
    y = np.asarray(y, np.float64)
    bad = failed | ~np.isfinite(y)
    n_out = int((~bad & ((y < lo) | (y > hi))).sum())
    y = np.where(bad, worst, y)
    n_cens = 0
    if name.startswith("log_"):
        low = ~bad & (y <= 0)
        n_cens = int(low.sum())
        y = np.log(np.where(low, lo, y))
    return y, n_out, n_cens


def check_sobol_size(n, d):
    """Raise :class:`~jaxvs.StudyError` when ``n`` Sobol' base samples of ``d`` quantities would run
    more than a study's runs (:data:`jaxvs._checks.RUNS_MAX`) in their largest call (the
    ``d`` AB matrices, ``n d`` runs)."""
    if is_integer(n) and is_integer(d) and n * d > RUNS_MAX:
        most = 2 ** int(np.floor(np.log2(max(RUNS_MAX // max(d, 1), 2))))
        raise StudyError(f"n = {n} Sobol' base samples of d = {d} quantities run n x d = "
                         f"{n * d} closed loops in one call, more than the {RUNS_MAX} runs of "
                         f"one study: give n <= {most}")


def sobol_study(base: Scenario, model: UncertaintyModel, n, *, seed=0,
                metrics=SOBOL_METRICS, chunk=128, condition_starts=True,
                confidence=CONFIDENCE, n_resamples=N_RESAMPLES, progress=True) -> SobolStudy:
    """Sobol' indices of the study metrics with respect to the model's quantities.

    ``n`` base samples (a power of two): ``n (d + 2)`` closed-loop runs through
    :func:`~jaxvs.studies.run_study` in chunks of ``chunk``, plus ``n`` more with other noise
    when the base has pixel noise. ``seed`` seeds the estimator's design, its bootstrap, the
    start redraws and (``seed + 1``, ``+ 2``, ``+ 3``; ``+ 4`` for the noise check) the pixel
    noise of the calls.

    Starts: with ``condition_starts`` and a model ``start_margin``, a point whose start lies
    too near the obstacle redraws ``q0`` deterministically from its own ``q0`` uniforms
    (:meth:`~jaxvs.studies.uncertainty.UncertaintyModel.from_unit` with a key): the runs follow the
    model's conditioned distribution, as in its Monte Carlo studies, and the function stays
    a deterministic function of independent inputs, so the estimator holds; the ``q0``
    indices are then those of the ``q0`` draw, and the obstacle's include its effect through
    the conditioning. Without, every point runs as drawn (starts may lie in the zone).

    Metrics: a failed run counts as the worst end of the range of matrix A's healthy runs;
    healthy values are kept as they are, also outside that range (:func:`censor`; module
    docstring); a metric not finite on some healthy run of A is dropped.
    """
    check_chunk(chunk)
    check_base(base)
    check_seed(seed)
    if not isinstance(model, UncertaintyModel):
        model = UncertaintyModel(model)
    model.check_shapes(base)
    validate(base)
    labels = model.dimension_labels(base)
    if not labels:
        raise StudyError("the uncertainty model samples no quantity (only Fixed fields)")
    check_sobol_size(n, len(labels))
    unknown = [k for k in metrics if k not in SOBOL_METRICS]
    if unknown:
        raise StudyError(f"unknown metrics {unknown}; choose from {SOBOL_METRICS}")
    metrics = list(metrics)
    noisy = bool(np.any(np.asarray(base.sensor.pixel_noise) > 0))
    conditioned = bool(condition_starts and model.start_margin is not None)
    key = jax.random.PRNGKey(seed) if conditioned else None
    calls, bounds, outside, censored, dropped, store = [], {}, {}, {}, {}, []
    t0 = time.perf_counter()

    def simulate_points(u, noise_seed, desc):
        batch = model.from_unit(base, np.asarray(u, np.float64).T, key=key)
        m = u.shape[1]
        res = run_study(lambda idx: take(batch, np.asarray(idx)), m, chunk=chunk,
                        noise_seed=noise_seed, noisy=bool(np.any(
                            np.asarray(batch.sensor.pixel_noise) > 0)),
                        progress=progress, desc=desc)
        return batch, res.metrics

    def func(u):
        k = len(calls)
        desc = ("sobol A", "sobol B", "sobol AB")[min(k, 2)]
        batch, met = simulate_points(u, seed + 1 + k, desc)
        y = _outputs(met, metrics)
        failed = np.asarray(met["status"]) != 0
        if k == 0:  # the range of matrix A's healthy runs
            for i, name in enumerate(metrics):
                ok = y[i][~failed]
                if name == "failed":
                    continue
                if ok.size == 0 or not np.all(np.isfinite(ok)):
                    dropped[name] = ("no healthy run" if ok.size == 0
                                     else "not finite on some healthy runs")
                    continue
                if name.startswith("log_") and ok.min() <= 0:
                    dropped[name] = "not positive on some healthy runs"
                    continue
                bounds[name] = [float(ok.min()), float(ok.max())]
        for i, name in enumerate(metrics):
            if name in bounds:
                y[i], n_out, n_cens = censor(y[i], failed, name, bounds[name])
                outside[name] = outside.get(name, 0) + n_out
                censored[name] = censored.get(name, 0) + n_cens
            elif name != "failed":
                y[i] = 0.0  # dropped: a constant output (indices 0), removed below
        calls.append({"call": desc.split()[1], "runs": int(u.shape[1]),
                      "failed": int(failed.sum())})
        if k < 2:
            store.append((np.asarray(u).T.copy(), quantity_values(model, batch),
                          start_clearance(batch), met))
        return y

    idx = sobol_indices(func, len(labels), n, seed=seed, confidence=confidence,
                        n_resamples=n_resamples, outputs=metrics, inputs=labels)
    keep = [i for i, k in enumerate(metrics) if k not in dropped]
    idx = dataclasses.replace(idx, outputs=[metrics[i] for i in keep], **{
        f: getattr(idx, f)[keep] for f in ("first_order", "total_order", "first_low",
                                           "first_high", "total_low", "total_high")})
    t_sobol = time.perf_counter() - t0

    noise_share = None
    if noisy:  # matrix A again with other pixel noise: the noise part of the variance
        u_a, _, _, met_a = store[0]
        _, met_b = simulate_points(u_a.T, seed + 4, "noise check")
        ya, yb = _outputs(met_a, metrics), _outputs(met_b, metrics)
        seen = [(_outputs(m, metrics), np.asarray(m["status"]) != 0)
                for m in (met_a, store[1][3])]  # A and B as the estimator saw them
        y_all = np.concatenate([y for y, _ in seen], 1)
        for i, name in enumerate(metrics):
            if name in bounds:
                y_all[i] = np.concatenate([censor(y[i], f, name, bounds[name])[0]
                                           for y, f in seen])
        with np.errstate(divide="ignore", invalid="ignore"):
            for i, name in enumerate(metrics):
                if name.startswith("log_"):
                    ya[i], yb[i] = np.log(ya[i]), np.log(yb[i])
        noise_share = {}
        for i, name in enumerate(metrics):
            if name in dropped:
                continue
            both = ((np.asarray(met_a["status"]) == 0) & (np.asarray(met_b["status"]) == 0)
                    if name != "failed" else np.ones(ya.shape[1], bool))
            both &= np.isfinite(ya[i]) & np.isfinite(yb[i])
            ok = np.isfinite(y_all[i])
            var = np.var(y_all[i][ok]) if ok.any() else 0.0
            noise_share[name] = (float(0.5 * np.mean((ya[i][both] - yb[i][both]) ** 2) / var)
                                 if both.any() and var > 0 else None)
    x_ab = np.concatenate([store[0][1], store[1][1]])
    clr_ab = np.concatenate([store[0][2], store[1][2]])
    met_ab = {k: np.concatenate([store[0][3][k], store[1][3][k]]) for k in store[0][3]}
    return SobolStudy(indices=idx, calls=calls, bounds=bounds, outside=outside,
                      censored=censored, dropped=dropped, noise_share=noise_share,
                      conditioned=conditioned,
                      samples=(x_ab, clr_ab, met_ab),
                      timings={"sobol_s": t_sobol, "total_s": time.perf_counter() - t0})


# ----------------------------------------------------------------------------- local

def _spec(model, base=None):
    """``((name, shape), …)`` of the sampled fields (or entries, ``"plant.m[2]"``), in the
    order of the dimensions, with the shapes of the scenario ``base`` (the paper's
    without)."""
    names = []
    for name, _ in model.dimensions(base):
        if name not in names:
            names.append(name)
    return tuple((k, model.shape(k, base)) for k in names)


def quantity_values(model: UncertaintyModel, batch: Scenario):
    """The values ``x`` (n, D) of the model's quantities in a batch (columns in the order
    of :meth:`~jaxvs.studies.uncertainty.UncertaintyModel.dimensions`, the batch's shapes)."""
    n = int(np.shape(batch.q0)[0])
    cols = [np.asarray(get_value(batch, k), np.float64).reshape(n, -1)
            for k, _ in _spec(model, batch)]
    return np.concatenate(cols, 1) if cols else np.zeros((n, 0))


def _insert(sc, x, spec):
    """``sc`` with the quantities set from ``x`` (D,) (a field, or one entry of it)."""
    c = 0
    for name, shape in spec:
        size = int(np.prod(shape, dtype=np.int64))
        sc = set_value(sc, name, x[c:c + size].reshape(shape))
        c += size
    return sc


@functools.lru_cache(maxsize=None)
def _jac_fn(spec, metrics, noisy, devices):
    """``jit(shard_map(vmap(jacfwd)))``: per run, the metrics (M,), their Jacobian (M, D)
    with respect to the quantities, and the status."""
    def one(sc, x, key):
        def f(x):
            m = simulate(_insert(sc, x, spec), save_every=0, key=key).metrics
            return jnp.stack([getattr(m, k) for k in metrics]), m
        jac, m = jax.jacfwd(f, has_aux=True)(x)
        return jnp.stack([getattr(m, k) for k in metrics]), jac, m.status

    mesh = Mesh(np.array([d for d in jax.devices() if d.id in devices]), ("batch",))
    spec_b = PartitionSpec("batch")
    sharding = NamedSharding(mesh, spec_b)
    if noisy:
        local = jax.shard_map(jax.vmap(one), mesh=mesh, in_specs=(spec_b, spec_b, spec_b),
                              out_specs=spec_b, check_vma=False)
        return jax.jit(local, in_shardings=(sharding,) * 3, out_shardings=sharding)
    local = jax.shard_map(jax.vmap(lambda sc, x: one(sc, x, None)), mesh=mesh,
                          in_specs=(spec_b, spec_b), out_specs=spec_b, check_vma=False)
    return jax.jit(lambda sc, x, _: local(sc, x), in_shardings=(sharding, sharding, None),
                   out_shardings=sharding)


def run_jacobians(batch: Scenario, x, spec, metrics=GRADIENT_METRICS, *, keys=None, chunk=64,
                  progress=False):
    """Metrics, Jacobians and status of every run of ``batch`` with respect to the
    quantities ``x`` (n, D) laid out by ``spec`` (``((field, shape), …)``), in chunks of
    ``chunk`` runs sharded over all devices (each device >= 2 runs). ``keys`` (n, 2) uint32:
    per-run pixel-noise keys (needed when a run has noise). Returns NumPy ``values`` (n, M),
    ``jac`` (n, M, D), ``status`` (n,)."""
    check_chunk(chunk)
    x = np.asarray(x)
    n = x.shape[0]
    noisy = keys is not None
    devices = tuple(d.id for d in jax.devices())
    n_dev = len(devices)
    padded = max(2, -(-chunk // n_dev)) * n_dev
    ensure_room()
    fn = _jac_fn(tuple(spec), tuple(metrics), noisy, devices)
    dtype = np.dtype(batch.dtype)
    from .._progress import bar as progress_bar

    vals, jacs, stats = [], [], []
    with progress_bar(total=n, unit="run", desc="jacobians", show=progress) as bar:
        for start in range(0, n, chunk):
            idx = np.arange(start, min(start + chunk, n))
            b = pad(take(batch, idx), padded)
            xc = pad(x[idx].astype(dtype), padded)
            kc = pad(np.asarray(keys)[idx], padded) if noisy else None
            v, j, s = fn(b, xc, kc)
            vals.append(np.asarray(v)[:idx.size])
            jacs.append(np.asarray(j)[:idx.size])
            stats.append(np.asarray(s)[:idx.size])
            bar.update(idx.size)
    return np.concatenate(vals), np.concatenate(jacs), np.concatenate(stats)


@dataclasses.dataclass
class LocalSensitivities:
    """Per-run exact derivatives on a Monte Carlo sample: ``x`` (n, D) the quantities,
    ``values`` (n, M) the metrics, ``jac`` (n, M, D) ``d metric / d quantity`` (metric units
    per quantity unit), ``status`` (n,)."""

    inputs: list
    metrics: list
    x: np.ndarray
    values: np.ndarray
    jac: np.ndarray
    status: np.ndarray
    design: str
    seed: int
    timings: dict

    @property
    def healthy(self):
        return self.status == 0

    def mask(self):
        """(n, M): healthy runs whose derivatives of that metric are all finite."""
        fin = np.all(np.isfinite(self.jac), axis=2) & np.isfinite(self.values)
        return fin & self.healthy[:, None]

    def spread(self):
        """Standard deviation of every quantity over the sample (D,)."""
        return np.std(self.x, axis=0)

    def importance(self, log=False):
        """``mean over masked runs of |d metric / d x_j| · std(x_j)`` (M, D), in metric
        units (NaN where no run is left); ``log``: of ``log metric`` (``|d m / d x| / |m|``,
        dimensionless; runs with ``m = 0`` masked)."""
        m = self.mask()
        jac = self.jac
        if log:
            m = m & (self.values != 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                jac = jac / np.abs(self.values)[:, :, None]
        a = np.abs(np.where(m[:, :, None], jac, 0.0)).sum(0)
        cnt = m.sum(0)[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(cnt > 0, a / cnt, np.nan) * self.spread()[None, :]

    def ranking(self, log=False):
        """``{metric: [{"quantity", "importance", "share"}, …]}`` sorted by importance
        (``share``: fraction of the metric's summed importance); ``log``: of ``log metric``,
        keyed ``log_<metric>``."""
        imp = self.importance(log=log)
        m = self.mask() & ((self.values != 0) if log else True)
        out = {}
        for i, name in enumerate(self.metrics):
            name = f"log_{name}" if log else name
            tot = np.nansum(imp[i])
            order = np.argsort(-np.nan_to_num(imp[i], nan=-1.0), kind="stable")
            out[name] = {"runs_used": int(m[:, i].sum()),
                         "ranking": [{"quantity": self.inputs[j], "importance": float(imp[i, j]),
                                      "share": float(imp[i, j] / tot) if tot > 0 else None}
                                     for j in order]}
        return out


def local_sensitivities(base: Scenario, model: UncertaintyModel, n_runs, *, seed=0,
                        metrics=GRADIENT_METRICS, chunk=64, progress=True) -> LocalSensitivities:
    """Exact per-run derivatives of ``metrics`` with respect to every quantity of ``model``
    on its Monte Carlo sample of ``n_runs`` runs (run ``i`` as
    :class:`~jaxvs.studies.MonteCarlo` ``(base, model, seed)`` builds it, with the model's
    design; pixel noise keyed by run from ``seed + 1``, as in
    :func:`~jaxvs.studies.monte_carlo`): one ``jacfwd`` per run, vmapped and sharded over
    devices, ``chunk`` runs per call."""
    check_chunk(chunk)
    if isinstance(n_runs, bool) or not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
        raise StudyError(f"n_runs must be an integer >= 1, got {n_runs!r}")
    unknown = [k for k in metrics if k not in GRADIENT_METRICS]
    if unknown:
        raise StudyError(f"unknown metrics {unknown}; choose from {GRADIENT_METRICS}")
    mc = MonteCarlo(base, model, seed)
    model = mc.model
    if not model.dimensions(base):
        raise StudyError("the uncertainty model samples no quantity (only Fixed fields)")
    t0 = time.perf_counter()
    idx = np.arange(n_runs)
    batch = validate_batch(mc.build(idx), idx)
    x = quantity_values(model, batch)
    keys = None
    if np.any(np.asarray(batch.sensor.pixel_noise) > 0):
        k0 = jax.random.PRNGKey(seed + 1)
        keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(k0, i))(idx))
    values, jac, status = run_jacobians(batch, x, _spec(model, base), metrics, keys=keys,
                                        chunk=chunk, progress=progress)
    return LocalSensitivities(inputs=model.dimension_labels(base), metrics=list(metrics), x=x,
                              values=values, jac=jac, status=status, design=model.design,
                              seed=int(seed), timings={"total_s": time.perf_counter() - t0})


# ----------------------------------------------------------------------------- comparisons

def compare_rankings(sobol: SobolIndices, local: LocalSensitivities):
    """Spearman rank correlation, per metric both analyses have, between the Sobol' total
    indices and the gradient importances of the quantities: ``{metric: {"rho", "p_value",
    "top_sobol", "top_gradient"}}`` (``rho`` None where a ranking is constant or missing);
    a ``log_X`` output is compared with the importances of ``log X``."""
    from scipy.stats import spearmanr

    if list(sobol.inputs) != list(local.inputs):
        raise StudyError("the two analyses must be of the same quantities")
    imp, imp_log = local.importance(), local.importance(log=True)
    out = {}
    for name in sobol.outputs:
        base = name.removeprefix("log_")
        if base not in local.metrics:
            continue
        st = sobol.total_order[sobol.outputs.index(name)]
        g = (imp_log if name.startswith("log_") else imp)[local.metrics.index(base)]
        ok = np.isfinite(st) & np.isfinite(g)
        rho = p = None
        if ok.sum() >= 3 and np.ptp(st[ok]) > 0 and np.ptp(g[ok]) > 0:
            r = spearmanr(st[ok], g[ok])
            rho, p = float(r.statistic if hasattr(r, "statistic") else r[0]), float(r.pvalue)
        out[name] = {"rho": rho, "p_value": p, "quantities": int(ok.sum()),
                     "top_sobol": [sobol.inputs[j] for j in np.argsort(-st)[:3]],
                     "top_gradient": [local.inputs[j]
                                      for j in np.argsort(-np.nan_to_num(g, nan=-1))[:3]]}
    return out

