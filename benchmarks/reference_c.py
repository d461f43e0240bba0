"""Driver of ``reference_c.c``: the paper's closed loop in C, vectorised over a batch of runs.

    import reference_c as rc
    lib = rc.build()                       # gcc, cached in benchmarks/_build/
    out = rc.simulate(2000, batch=4096, dtype="float32", plant={"m2": m2s}, threads=2)
    out["final"], out["metrics"]["ise"], out["run_s"]

The C loop is the loop of ``reference_numpy.py`` and of ``jaxvs.simulate`` on the paper
scenario (docs/model.md §2-§8: RK4 at a fixed dt, the metrics of §8.4, the status checks of
§8.5), written the way a C programmer would write it for speed: structure of arrays, tiles of
runs that stay in cache over all their steps, one vectorised loop over the runs of a tile
per RK4 stage. It is a speed reference for ``bench.py`` ("how far is jaxvs from the
hardware") and a third implementation for the tests. Per run: the state and the plant
(``m1 m2 lc1 lc2 I1 I2``); every other parameter is one value for the batch, from
``reference_numpy.paper_params`` (the gains are its scalars: ``Lambda``, ``K``, ``Gamma``,
``L`` are multiples of the identity).

Compiler flags (``FLAGS``): ``-O3 -march=native`` (vectorisation for this CPU),
``-fno-math-errno`` (lets ``sqrt`` be one vector instruction; it changes no value, only that
libm does not set ``errno``) and ``-ffp-contract=off``: no fusion of ``a * b + c`` into one
multiply-add, so that every operation rounds as NumPy's do and the C loop differs from
``reference_numpy`` only by its sin/cos polynomials and ``sqrt`` for ``hypot``
(``-ffp-contract=fast`` ran no faster on the benchmark's 2-core AMD EPYC: 1.70e7 against
1.73e7 float32 and 6.3e6 against 6.2e6 float64 run-steps/s, one thread, batch 4096). No
``-ffast-math``: it would let gcc reorder sums and assume no NaN or inf, which the status
checks read. Tiles of ``TILE`` = 32 runs: a tile's working set (12 kB float32, 24 kB float64)
stays in the L1 cache; 64 ran about 12 % slower there, 1024 several times slower (on a
loaded machine: indicative). Only the standard library: ``ctypes`` loads the compiled
library; ``gcc`` must be on ``PATH`` (:func:`available` says why not otherwise).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reference_numpy as ref  # noqa: E402

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "reference_c.c"
BUILD_DIR = HERE / "_build"   # git-ignored
COMPILER = "gcc"
FLAGS = ("-O3", "-march=native", "-std=c99", "-fPIC", "-fno-math-errno", "-ffp-contract=off")
TILE = 32   # runs per tile (a tile's working set stays in the L1 cache)
NX, NMET = 19, 8
PLANT_FIELDS = ("m1", "m2", "lc1", "lc2", "I1", "I2")
METRICS = ("ise", "effort", "zone_penalty", "max_err", "min_clearance", "max_tau", "status",
           "t_fail")
FORCE_MODES = {"refractory": 0, "attractive": 1, "off": 2}
# the run's own limits and window (docs/model.md §8.4-§8.5, jaxvs.Scenario's defaults)
RUN_DEFAULTS = dict(transient=2.0, max_joint_speed=100.0, min_det_rel=1e-3)


class Library:
    """The compiled library: ``run(dtype)`` is the C entry point of that dtype."""

    def __init__(self, path, compile_s, cached, flags):
        self.path, self.compile_s, self.cached, self.flags = str(path), compile_s, cached, flags
        self._dll = ctypes.CDLL(self.path)
        self._fns = {}
        for dtype, name in (("float64", "vs_run_f64"), ("float32", "vs_run_f32")):
            fn = getattr(self._dll, name)
            real = ctypes.c_double if dtype == "float64" else ctypes.c_float
            fn.argtypes = [ctypes.c_long] * 5 + [ctypes.POINTER(ctypes.c_double)] * 2 \
                + [ctypes.POINTER(real)] * 2
            fn.restype = ctypes.c_int
            self._fns[dtype] = fn
            sc = getattr(self._dll, name.replace("run", "sincos"))
            sc.argtypes = [ctypes.c_long] + [ctypes.POINTER(real)] * 3
            sc.restype = None
            self._fns["sincos", dtype] = sc

    def run(self, dtype):
        """The C loop of ``dtype`` ('float32' or 'float64')."""
        return self._fns[dtype]

    def sincos(self, x):
        """The C loop's own sin and cos of the values ``x`` (float32 or float64 array)."""
        x = np.ascontiguousarray(x)
        dtype = str(x.dtype)
        real = ctypes.c_double if dtype == "float64" else ctypes.c_float
        s, c = np.empty_like(x), np.empty_like(x)
        self._fns["sincos", dtype](x.size, *(a.ctypes.data_as(ctypes.POINTER(real))
                                             for a in (x, s, c)))
        return s, c


def available():
    """``None`` if the C compiler is there, else the reason (for a benchmark row)."""
    return None if shutil.which(COMPILER) else f"no C compiler ({COMPILER} not on PATH)"


@functools.lru_cache(maxsize=None)
def _compiler_version(compiler):
    return subprocess.run([compiler, "--version"], capture_output=True, text=True).stdout


def _key(flags):
    """The library's name: a hash of the source, the flags and the compiler's version."""
    h = hashlib.sha256(SOURCE.read_bytes() + " ".join(flags).encode()
                       + _compiler_version(COMPILER).encode())
    return h.hexdigest()[:16]


_LOADED = {}


def build(force=False, flags=FLAGS):
    """Compile ``reference_c.c`` (float and double objects, one shared library) into
    ``benchmarks/_build/`` unless a library of this source, these flags and this compiler is
    there already (``force``: compile anyway, to time it). Returns a :class:`Library` whose
    ``compile_s`` is the gcc time (0 when cached). Raises ``RuntimeError`` if gcc is missing or
    fails."""
    why = available()
    if why:
        raise RuntimeError(why)
    flags = tuple(flags)
    key = _key(flags)
    target = BUILD_DIR / f"reference_c-{key}.so"
    if not force and key in _LOADED:
        return _LOADED[key]
    compile_s, cached = 0.0, target.exists() and not force
    if not cached:
        BUILD_DIR.mkdir(exist_ok=True)
        with tempfile.TemporaryDirectory(dir=BUILD_DIR) as tmp:
            t0 = time.perf_counter()
            objs = []
            for name, extra in (("f32.o", ["-DVS_FLOAT"]), ("f64.o", [])):
                obj = os.path.join(tmp, name)
                _gcc([*flags, *extra, "-c", str(SOURCE), "-o", obj])
                objs.append(obj)
            so = os.path.join(tmp, "lib.so")
            _gcc(["-shared", "-o", so, *objs, "-lm"])
            compile_s = time.perf_counter() - t0
            os.replace(so, target)   # atomic: concurrent builds never see half a file
    lib = Library(target, compile_s, cached, flags)
    _LOADED[key] = lib
    return lib


def _gcc(args):
    proc = subprocess.run([COMPILER, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{COMPILER} failed: {proc.stderr.strip()[-2000:]}")


def config(dt=1e-3, **overrides):
    """The batch-wide parameters (the ``cfg`` array of reference_c.c) from
    ``reference_numpy.paper_params(**overrides)`` plus ``dt`` and ``transient``,
    ``max_joint_speed``, ``min_det_rel`` (defaults: ``RUN_DEFAULTS``)."""
    run = {k: overrides.pop(k, v) for k, v in RUN_DEFAULTS.items()}
    p = ref.paper_params(**overrides)
    for k in ("lam", "K", "gamma", "L"):
        if np.ndim(p[k]) != 0:
            raise ValueError(f"{k} must be one number for the batch (a multiple of the "
                             "identity); the C loop varies only the plant per run")
    if p["force_mode"] not in FORCE_MODES:
        raise ValueError(f"force_mode must be one of {tuple(FORCE_MODES)}, got "
                         f"{p['force_mode']!r}")
    kc = p["alpha"] * p["f"] / p["depth"]
    values = [p["l1"], p["l2"], p["gravity"], kc, p["center"][0], p["center"][1], p["radius"],
              p["omega"], 0.0, p["b0"], p["b1"], p["obstacle"][0], p["obstacle"][1],
              p["obstacle_radius"], p["r_act"], p["k_force"], FORCE_MODES[p["force_mode"]],
              p["Mm"], p["Bb"], p["Kk"], p["lam"], p["K"], p["gamma"], p["L"], p["xi_d"][0],
              p["xi_d"][1], dt, run["transient"], run["max_joint_speed"], run["min_det_rel"]]
    return np.array(values, np.float64)


def plant_array(batch, plant=None):
    """(6, batch) float64 array of the per-run plant ``m1 m2 lc1 lc2 I1 I2``: the paper's
    (docs/model.md §2) where ``plant`` (a dict of scalars or (batch,) arrays) gives none."""
    p = ref.paper_params()
    plant = dict(plant or {})
    unknown = set(plant) - set(PLANT_FIELDS)
    if unknown:
        raise KeyError(f"unknown plant fields {sorted(unknown)}; per run: {PLANT_FIELDS}")
    return np.ascontiguousarray(np.stack([np.broadcast_to(
        np.asarray(plant.get(k, p[k]), np.float64), (batch,)) for k in PLANT_FIELDS]))


_POOLS = {}


def _pool(n):
    """A pool of ``n`` worker threads, kept for the next call."""
    if n not in _POOLS:
        _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="reference_c")
    return _POOLS[n]


def simulate(n_steps, batch=None, x0=None, plant=None, dtype="float64", dt=1e-3, threads=1,
             tile=TILE, lib=None, **params):
    """Run a batch of paper runs for ``n_steps`` RK4 steps of ``dt`` in C.

    ``x0``: (B, 19) initial states (default ``reference_numpy.initial_state`` of the paper
    parameters: the prior ``theta_hat0`` is the paper plant's, whatever ``plant`` says, as in
    jaxvs); ``plant``: per-run plant fields (:func:`plant_array`); ``params``: batch-wide
    overrides of ``reference_numpy.paper_params`` and of ``RUN_DEFAULTS``; ``threads``: the
    batch is split into that many contiguous parts run at once (ctypes releases the GIL).

    Returns a dict: ``final`` (B, 19) of ``dtype``, ``metrics`` (a dict of (B,) arrays, the
    fields of ``jaxvs.Metrics``: ``status`` int32, ``param_error`` from the final estimates)
    and ``run_s``, the wall time of the C calls alone.
    """
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    if x0 is None:
        x0 = ref.initial_state(ref.paper_params(), 1 if batch is None else batch)
    x0 = np.asarray(x0, np.float64)
    if x0.ndim != 2 or x0.shape[1] != NX or (batch is not None and x0.shape[0] != batch):
        raise ValueError(f"x0 must have shape (batch, {NX}), got {x0.shape}")
    b = x0.shape[0]
    if not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    lib = lib or build()
    cfg = config(dt, **params)
    pl = plant_array(b, plant)
    x = np.ascontiguousarray(x0.T, dtype=dtype)          # (19, B): structure of arrays
    met = np.empty((NMET, b), dtype)
    fn = lib.run(dtype)
    real = ctypes.c_double if dtype == "float64" else ctypes.c_float
    args = (cfg.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
            pl.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
            x.ctypes.data_as(ctypes.POINTER(real)), met.ctypes.data_as(ctypes.POINTER(real)))
    # contiguous parts of whole tiles' worth of vector lanes (16 runs)
    edges = [min(b, (b * i // threads + 15) // 16 * 16) for i in range(threads)] + [b]
    parts = [(lo, hi) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]
    pool = _pool(len(parts)) if len(parts) > 1 else None   # (started before the clock)
    t0 = time.perf_counter()
    if pool is None:
        codes = [fn(b, 0, b, n_steps, tile, *args)]
    else:
        codes = list(pool.map(lambda r: fn(b, r[0], r[1], n_steps, tile, *args), parts))
    run_s = time.perf_counter() - t0
    if any(codes):
        raise MemoryError("reference_c: could not allocate a tile's scratch memory")
    metrics = {k: met[i] for i, k in enumerate(METRICS)}
    metrics["status"] = metrics["status"].astype(np.int32)
    theta = ref.theta_true({k: pl[i] for i, k in enumerate(PLANT_FIELDS)})   # (7, B)
    th_hat = x[4:11].astype(np.float64)
    metrics["param_error"] = (np.linalg.norm(th_hat - theta, axis=0)
                              / np.linalg.norm(theta, axis=0)).astype(dtype)
    return dict(final=x.T.copy(), metrics=metrics, run_s=run_s)
