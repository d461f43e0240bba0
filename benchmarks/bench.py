"""The jaxvs benchmark: forward throughput, baselines, gradient cost and scaling.

    python benchmarks/bench.py            # full run (about 10 min on 2 CPU cores)
    python benchmarks/bench.py --suite    # the same, then the test suite's time (about 40 min):
                                          # the committed benchmarks/results.json
    python benchmarks/bench.py --quick    # small run (about 1.5 min), used by
    tests/test_benchmarks.py

Prints tables and writes JSON atomically: a full run to ``--out`` (default
``benchmarks/results.json``, the committed figures); a ``--quick`` run only to ``--out`` when
it is given, so that it never replaces the committed full results. A *run-step* is one RK4
step of one closed loop (docs/model.md §8), so throughput is
``batch * n_steps / seconds``. Compile time is measured apart from run time (``lower`` +
``compile``); run times are the best of ``--reps`` calls after one warm-up call, because the
machine may be shared. The gradient tables time their modes in turn (at least 5 rounds, each
calling every mode once), so that a ratio to the forward pass compares calls made close
together; each row also gives the lowest and highest ratio within a round.

Before its time counts, every implementation is checked against jaxvs: the NumPy batch
version (``reference_numpy.simulate_rk4``, same dt and steps), the C loop
(``reference_c.c``, hand-vectorised over the batch, ``gcc -O3 -march=native``; skipped
without gcc) and ``scipy.integrate.solve_ivp`` (one run at a time, as python-control's
``input_output_response`` does).

On CPU the process asks XLA for ``--host-devices`` host devices (default: the usable cores)
with ``--xla_force_host_platform_device_count`` so that the "sharded" rows can split a batch
over the cores with ``shard_map``; single-device rows use device 0 only. The library itself
sets no flags.

``--suite`` times, after the rows, the README's test command (``python -m pytest``: the full
suite with the project's ``-n auto``) and the quick loop (``python -m pytest -m "not slow"``),
each a fresh process from the repository root in this interpreter's environment (the
process's own ``XLA_FLAGS`` are not passed on), so that the gradient ratio, the compile times
and the suite's time are measured side by side in one run. The virtual environment and the
install of the README's command are not timed.
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import sys
import time


RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json")


def _parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small run (about 1.5 min)")
    ap.add_argument("--out", default=None,
                    help="JSON file of the results (default: benchmarks/results.json for a full "
                         "run; none for --quick)")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions (best is kept)")
    ap.add_argument("--host-devices", type=int, default=None,
                    help="XLA host devices for the sharded rows (default: usable cores)")
    ap.add_argument("--suite", action="store_true",
                    help="also time the test suite and its quick loop (about 30 min more)")
    ap.add_argument("--max-batch", type=int, default=None,
                    help="largest batch of the throughput table (default 16384; 1048576 on GPU)")
    return ap.parse_args(argv)


def output_path(args):
    """Where the JSON goes: ``--out`` if given, else benchmarks/results.json for a full run
    and nowhere for ``--quick`` (a quick run never replaces the committed full results)."""
    return args.out or (None if args.quick else RESULTS)


ARGS = _parse() if __name__ == "__main__" else None
ENV0 = dict(os.environ)  # the environment before the host-device flag below (for --suite)
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
if ARGS is not None:
    _nd = ARGS.host_devices or CORES
    if _nd > 1 and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + f" --xla_force_host_platform_device_count={_nd}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # float64 rows; float32 scenarios stay float32

import jaxvs  # noqa: E402
from jaxvs._io import write_json  # noqa: E402
from jaxvs._speed.remat import SEGMENT, segment  # noqa: E402
from jaxvs.sim.rollout import loop_carry  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reference_c as rc  # noqa: E402
import reference_numpy as ref  # noqa: E402
from timing import ratio_spread, round_robin, span  # noqa: E402

DT = 1e-3


# --- helpers ----------------------------------------------------------------------------------

def scenario(dtype, n_steps, **changes):
    """The paper scenario over ``n_steps`` steps of 1 ms."""
    return jaxvs.paper_scenario(duration=round(n_steps * DT, 9), dtype=dtype, **changes)


def batched(sc, batch):
    """``sc`` with every array leaf broadcast to a leading batch axis (all leaves vary)."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (batch,)
                                                             + np.shape(a)), sc)


def forward_fn(devices=None):
    """``jit(vmap(simulate))`` returning the final state (19 components; 23 for three links)
    and the metrics;
    with ``devices`` the batch is split over them with ``shard_map``."""
    def run(s):
        r = jaxvs.simulate(s, save_every=0)
        return r.final.flat(), r.metrics

    f = jax.vmap(run)
    if devices:
        from jax.sharding import Mesh
        from jax.sharding import PartitionSpec as P
        mesh = Mesh(np.array(devices), ("batch",))
        f = jax.shard_map(f, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"),
                          check_vma=False)
    return jax.jit(f, compiler_options=jaxvs.compiler_options())


def compile_timed(f, *args):
    t0 = time.perf_counter()
    c = f.lower(*args).compile()
    return c, time.perf_counter() - t0


def best_time(f, *args, reps=3):
    """Best wall time of ``reps`` calls (after one warm-up call) and the last result."""
    out = jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def final_np(flat):
    """(B, 19) NumPy float64 array of the final states (``State.flat()``)."""
    return np.asarray(flat, np.float64)


def rel_err(a, b):
    """max |a - b| / (1 + |b|), componentwise over everything."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))


_JAXVS_FINAL = {}   # (dtype, n_steps) -> final flat state (19,) of one paper run
_FINALS = {}        # (dtype, batch, n_steps) -> final states (B, 19) of the timed jaxvs runs
_ISE = {}           # (dtype, batch, n_steps) -> ISE (B,) of the timed jaxvs runs
_COMPILED = {}      # (dtype, batch, n_steps, devices) -> (compiled forward, compile seconds)


def compiled_forward(dtype, b, n, devices=None):
    """Compiled ``forward_fn`` for a batch of ``b`` paper runs of ``n`` steps (cached)."""
    key = (dtype, b, n, len(devices) if devices else 1)
    if key not in _COMPILED:
        _COMPILED[key] = compile_timed(forward_fn(devices), batched(scenario(dtype, n), b))
    return _COMPILED[key]


def jaxvs_final(dtype, n_steps):
    """Final flat state (19,) of one paper run of ``n_steps`` steps, cached."""
    key = (dtype, n_steps)
    for (dt_, b, n), x in _FINALS.items():
        if key not in _JAXVS_FINAL and (dt_, n) == key:
            _JAXVS_FINAL[key] = x[0]
    if key not in _JAXVS_FINAL:
        r = jaxvs.simulate(scenario(dtype, n_steps), save_every=0)
        _JAXVS_FINAL[key] = np.asarray(r.final.flat(), np.float64)
    return _JAXVS_FINAL[key]


def jaxvs_ise(dtype, n_steps):
    """ISE of one paper run of ``n_steps`` steps (a timed forward row's, else one run)."""
    for (dt_, b, n), v in _ISE.items():
        if (dt_, n) == (dtype, n_steps):
            return float(v[0])
    return float(jaxvs.simulate(scenario(dtype, n_steps), save_every=0).metrics.ise)


def hlo_stats(compiled):
    """Fusion and sine/cosine counts of a compiled program's optimised HLO."""
    import re
    txt = compiled.as_text()
    return {"fusions": len(re.findall(r" fusion\(", txt)),
            "sin_cos": len(re.findall(r" (?:sine|cosine)\(", txt)),
            "conditionals": len(re.findall(r" conditional\(", txt))}


def table(title, header, rows):
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print(f"\n{title}")
    print("  " + "  ".join(str(h).rjust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  " + "  ".join(str(v).rjust(w) for v, w in zip(r, widths)))


def g(x, d=3):
    return f"{x:.{d}g}" if isinstance(x, float) else str(x)


# --- sections ---------------------------------------------------------------------------------

def check_correctness(quick):
    """jaxvs float64 vs NumPy float64 (same dt, steps) and vs solve_ivp (rtol 1e-10)."""
    n = 100 if quick else 2000
    p = ref.paper_params()
    x_np = ref.simulate_rk4(p, ref.initial_state(p, 2), DT, n)
    x_jx = jaxvs_final("float64", n)
    e_np = rel_err(x_jx[None], x_np)
    n_ivp = 100 if quick else 500
    x_ivp = ref.simulate_scipy(p, ref.initial_state(p)[0], n_ivp * DT, rtol=1e-10, atol=1e-10)
    e_ivp = float(np.max(np.abs(jaxvs_final("float64", n_ivp)[:2] - x_ivp[:2])))
    # RK4's own truncation error at 1 ms: largest in the stiff start-up (670 N m at t = 0),
    # then it decays with the contracting loop: measured 1.85e-6 rad at 0.1 s (5.6e-9 at
    # dt = 0.25 ms: fourth order) and 5.7e-8 rad at 0.5 s.
    tol_ivp = 1e-5 if quick else 1e-6
    res = {"numpy_float64": {"t_end_s": n * DT, "max_rel_err": e_np, "tol": 1e-8,
                             "agree": e_np <= 1e-8},
           "scipy_rk45_rtol1e-10": {"t_end_s": n_ivp * DT, "max_abs_err_q_rad": e_ivp,
                                    "tol": tol_ivp, "agree": e_ivp <= tol_ivp}}
    table("Correctness before timing (jaxvs float64 final state)", ["against", "t_end s",
          "error", "tol", "agree"],
          [["NumPy float64, same RK4 steps", n * DT, g(e_np), 1e-8, e_np <= 1e-8],
           ["solve_ivp RK45 rtol=1e-10 (q, rad)", n_ivp * DT, g(e_ivp), tol_ivp,
            e_ivp <= tol_ivp]])
    return res


def forward_throughput(quick, reps, max_batch, host_devices):
    """run-steps/s of jit(vmap(simulate)) for batch sizes and both dtypes."""
    on_gpu = jax.default_backend() == "gpu"
    if quick:
        batches = [256]
    else:
        top = max_batch or (1 << 20 if on_gpu else 16384)
        batches = [b for b in (1, 4, 16, 64, 256, 1024, 4096, 16384, 65536, 262144, 1 << 20)
                   if b <= top]
    target = 2e6 * (20 if on_gpu else 1)  # run-steps per timed call
    rows, out = [], []
    for dtype in ("float32", "float64"):
        if quick and dtype == "float64":
            continue
        for b in batches:
            n = 100 if quick else int(min(4000, max(50, target // b)))
            forms = [("1 device", None)]
            if host_devices and len(host_devices) > 1 and b % len(host_devices) == 0 \
                    and b >= (64 if dtype == "float32" else 1024):
                forms.append((f"sharded x{len(host_devices)}", host_devices))
            for form, devs in forms:
                sc = batched(scenario(dtype, n), b)
                c, tc = compiled_forward(dtype, b, n, devs)
                tr, (flat, m) = best_time(c, sc, reps=reps)
                xf = final_np(flat)
                _FINALS.setdefault((dtype, b, n), xf)
                _ISE.setdefault((dtype, b, n), np.asarray(m.ise, np.float64))
                # every run of the batch is the paper run: all rows must agree (to rounding)
                err = rel_err(xf, xf[:1])
                rec = dict(dtype=dtype, batch=b, form=form, n_steps=n, compile_s=tc,
                           run_s=tr, run_steps_per_s=b * n / tr, us_per_step=1e6 * tr / n,
                           rows_max_rel_spread=err, batch_agrees_with_single_run=bool(
                               np.all(np.isfinite(xf)) and err <= 1e-5), **hlo_stats(c))
                out.append(rec)
                rows.append([dtype, b, form, n, g(tc), g(tr), f"{b * n / tr:.3e}",
                             rec["fusions"], rec["sin_cos"]])
                print(f"  ... {dtype} batch {b} {form}: {b * n / tr:.3e} run-steps/s",
                      flush=True)
    table("Forward throughput (jit(vmap(simulate)), all scenario leaves batched, save_every=0)",
          ["dtype", "batch", "form", "steps", "compile s", "run s", "run-steps/s", "fusions",
           "sin/cos"], rows)
    return out


def numpy_baseline(quick, reps, fwd):
    """NumPy batch version (reference_numpy.simulate_rk4), checked against jaxvs first."""
    p = ref.paper_params()
    batches = [256] if quick else [1, 64, 1024, 4096, 16384]
    rows, out = [], []
    for dtype in ("float32", "float64"):
        for b in batches:
            n = 100 if b >= 256 else 400
            x0 = ref.initial_state(p, b)
            npdt = np.float32 if dtype == "float32" else np.float64
            ref.simulate_rk4(p, x0, DT, 2, npdt)
            # The jaxvs programs of the same batch, timed alternately with NumPy so that both
            # see the same load on a shared machine.
            jx = {("1 device" if k[3] == 1 else f"sharded x{k[3]}"): (c, batched(
                scenario(dtype, k[2]), b), k[2]) for k, (c, _) in _COMPILED.items()
                if k[0] == dtype and k[1] == b}
            best, jbest = float("inf"), {k: float("inf") for k in jx}
            for _ in range(reps):
                t0 = time.perf_counter()
                xf = ref.simulate_rk4(p, x0, DT, n, npdt)
                best = min(best, time.perf_counter() - t0)
                for k, (c, sc, _) in jx.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(c(sc))
                    jbest[k] = min(jbest[k], time.perf_counter() - t0)
            tol = 1e-4 if dtype == "float32" else 1e-8
            jx_final = _FINALS.get((dtype, b, n))
            err = rel_err(xf, jx_final if jx_final is not None else jaxvs_final(dtype, n)[None])
            rate = b * n / best
            jrate = {k: b * jx[k][2] / jbest[k] for k in jx}
            rec = dict(dtype=dtype, batch=b, n_steps=n, run_s=best, run_steps_per_s=rate,
                       max_rel_err_vs_jaxvs=err, tol=tol, agree=err <= tol,
                       jaxvs_same_time_run_steps_per_s=jrate,
                       jaxvs_1dev_over_numpy=(jrate["1 device"] / rate) if "1 device" in jrate
                       else None,
                       jaxvs_best_over_numpy=(max(jrate.values()) / rate) if jrate else None)
            out.append(rec)
            rows.append([dtype, b, n, f"{rate:.3e}", g(err, 2), err <= tol,
                         g(rec["jaxvs_1dev_over_numpy"]) if jx else "-",
                         g(rec["jaxvs_best_over_numpy"]) if jx else "-"])
    table("NumPy batch baseline (reference_numpy.simulate_rk4); ratios from jaxvs runs timed "
          "alternately with it",
          ["dtype", "batch", "steps", "run-steps/s", "err vs jaxvs", "agree",
           "jaxvs 1-dev / NumPy", "jaxvs best / NumPy"], rows)
    return out


def c_reference(quick, reps):
    """The C loop (reference_c.c: the paper loop hand-vectorised over the batch, gcc -O3
    -march=native) at the dtype, batch and steps of the jaxvs forward rows, on one thread
    and on every core; checked against jaxvs first, timed alternately with the jaxvs
    programs of the same batch. Without gcc the row says "skipped" (never a failure)."""
    title = "C reference (-O3 -march=native)"
    why = rc.available()
    if why is None:
        try:
            lib = rc.build(force=True)   # a fresh compile, timed
        except RuntimeError as e:
            why = f"gcc failed: {e}"
    if why is not None:
        print(f"\n{title}: skipped: {why}")
        return dict(skipped=why, rows=[])
    batches = [256] if quick else [1, 64, 1024, 4096, 16384]
    threads = [1] + ([CORES] if CORES > 1 else [])
    rows, out = [], []
    for dtype in ("float32", "float64"):
        for b in batches:
            progs = {k: (c, k[2]) for k, (c, _) in _COMPILED.items()
                     if k[0] == dtype and k[1] == b}
            steps = sorted({n for _, n in progs.values()}) or [100 if b >= 256 else 400]
            n = steps[-1]
            jx = {("1 device" if k[3] == 1 else f"sharded x{k[3]}"): (c, batched(
                scenario(dtype, k[2]), b), k[2]) for k, (c, kn) in progs.items() if kn == n}
            for th in threads:
                rc.simulate(2, batch=b, dtype=dtype, threads=th, lib=lib)  # warm-up
            best = {th: float("inf") for th in threads}
            jbest = {k: float("inf") for k in jx}
            for _ in range(reps):
                for th in threads:  # (the results do not depend on the threads)
                    r = rc.simulate(n, batch=b, dtype=dtype, threads=th, lib=lib)
                    best[th] = min(best[th], r["run_s"])
                for k, (c, sc, _) in jx.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(c(sc))
                    jbest[k] = min(jbest[k], time.perf_counter() - t0)
            tol = 1e-4 if dtype == "float32" else 1e-8
            jx_final = _FINALS.get((dtype, b, n))
            err = rel_err(r["final"], jx_final if jx_final is not None
                          else jaxvs_final(dtype, n)[None])
            ise_j = jaxvs_ise(dtype, n)
            err_ise = float(np.max(np.abs(r["metrics"]["ise"] - ise_j)) / abs(ise_j))
            ok = bool(err <= tol and err_ise <= tol and np.all(r["metrics"]["status"] == 0))
            jrate = {k: b * jx[k][2] / jbest[k] for k in jx}
            j1 = jrate.get("1 device")
            jb = max(jrate.values()) if jrate else None
            for th in threads:
                rate = b * n / best[th]
                rec = dict(dtype=dtype, batch=b, n_steps=n, threads=th, run_s=best[th],
                           run_steps_per_s=rate, max_rel_err_vs_jaxvs=err,
                           ise_rel_err_vs_jaxvs=err_ise, tol=tol, agree=ok,
                           jaxvs_same_time_run_steps_per_s=jrate,
                           jaxvs_1dev_over_c=(j1 / rate) if j1 else None,
                           jaxvs_best_over_c=(jb / rate) if jb else None)
                out.append(rec)
                rows.append([dtype, b, n, th, f"{rate:.3e}", g(err, 2), g(err_ise, 2), ok,
                             g(rec["jaxvs_1dev_over_c"]) if j1 else "-",
                             g(rec["jaxvs_best_over_c"]) if jb else "-"])
            print(f"  ... C {dtype} batch {b}: " + ", ".join(
                f"{th} thread(s) {b * n / best[th]:.3e}" for th in threads) + " run-steps/s",
                flush=True)
    table(f"{title}: reference_c.c, gcc {lib.compile_s:.2g} s (both dtypes); ratios from "
          "jaxvs runs timed alternately with it",
          ["dtype", "batch", "steps", "threads", "run-steps/s", "err vs jaxvs", "ISE err",
           "agree", "jaxvs 1-dev / C", "jaxvs best / C"], rows)
    return dict(skipped=None, compile_s=lib.compile_s, flags=list(lib.flags), tile=rc.TILE,
                rows=out)


def scipy_baseline(quick, fwd):
    """solve_ivp (RK45) one run at a time, checked against jaxvs float64 first."""
    p = ref.paper_params()
    n = 100 if quick else 2000
    runs = 1 if quick else 3
    x0 = ref.initial_state(p)[0]
    out, rows = [], []
    for rtol, atol in ((1e-6, 1e-9),):
        t0 = time.perf_counter()
        for _ in range(runs):
            xf = ref.simulate_scipy(p, x0, n * DT, rtol=rtol, atol=atol)
        per_run = (time.perf_counter() - t0) / runs
        err = float(np.max(np.abs(xf[:2] - jaxvs_final("float64", n)[:2])))
        rate = n / per_run
        jx_best = max((r["run_steps_per_s"] for r in fwd if r["dtype"] == "float64"),
                      default=None)
        jx_b1 = [r["run_steps_per_s"] for r in fwd if r["dtype"] == "float64"
                 and r["batch"] == 1]
        rec = dict(method="RK45", rtol=rtol, atol=atol, t_end_s=n * DT, s_per_run=per_run,
                   equivalent_run_steps_per_s=rate, max_abs_err_q_rad=err, tol=1e-5,
                   agree=err <= 1e-5,
                   jaxvs_f64_best_over_scipy=(jx_best / rate) if jx_best else None,
                   jaxvs_f64_batch1_over_scipy=(jx_b1[0] / rate) if jx_b1 else None)
        out.append(rec)
        rows.append([f"RK45 rtol={rtol:g}", n * DT, g(per_run), f"{rate:.3e}", g(err, 2),
                     err <= 1e-5, g(rec["jaxvs_f64_batch1_over_scipy"] or float("nan")),
                     g(rec["jaxvs_f64_best_over_scipy"] or float("nan"))])
    table("scipy.integrate.solve_ivp, one run at a time (run-steps = t_end / 1 ms)",
          ["method", "t_end s", "s/run", "run-steps/s", "|q err| rad", "agree",
           "jaxvs f64 batch 1 / scipy", "jaxvs f64 best / scipy"], rows)
    return out


def tune_checkpoint(b, n):
    """The tuner's default ``checkpoint_every`` for the benchmark's objective (``b`` runs,
    ``n`` steps): one segment where every step's state fits (``jaxvs._speed.remat``)."""
    ticks, size = loop_carry(scenario("float32", n))
    return segment(ticks, b * size)


def tuning_objective(b, n):
    """The benchmark's tuning objective and its point: ``objective(log_gains,
    checkpoint_every)``, the mean weighted ISE, effort and zone penalty of the paper scenario
    (float32, ``n`` steps) over ``b`` payloads (0-1 kg), with ``Lambda`` and ``K`` diagonal
    at ``exp(log_gains)``; and the 4 log gains of the paper's values."""
    sc0 = scenario("float32", n)
    payload = jnp.linspace(0.0, 1.0, b, dtype=jnp.float32)  # a batch of different plants
    sc0 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), sc0)
    w = jnp.array([1e-4, 1e-3, 1e3], jnp.float32)  # w_e (1/px² s), w_u, w_z (1/m² s)

    def objective(log_gains, checkpoint_every):
        law = sc0.controller.replace(Lambda=jnp.diag(jnp.exp(log_gains[:2])),
                                     K=jnp.diag(jnp.exp(log_gains[2:])))

        def one(pl):
            s = sc0.replace(controller=law, plant=sc0.plant.replace(payload=pl))
            m = jaxvs.simulate(s, save_every=0, checkpoint_every=checkpoint_every).metrics
            return w[0] * m.ise + w[1] * m.effort + w[2] * m.zone_penalty

        return jnp.mean(jax.vmap(one)(payload))

    return objective, jnp.log(jnp.array([15.0, 15.0, 100.0, 100.0], jnp.float32))


def gradient_cost(quick, reps):
    """Gradient of the tuning objective against its forward pass (float32)."""
    b = 4 if quick else 64
    n = 50 if quick else 2000
    c = 10 if quick else 50
    seg = tune_checkpoint(b, n)
    objective, x = tuning_objective(b, n)
    jit = functools.partial(jax.jit, compiler_options=jaxvs.compiler_options())
    modes = [("forward (value)", jit(lambda v: objective(v, 0))),
             ("reverse, checkpoint_every=0", jit(jax.grad(lambda v: objective(v, 0)))),
             (f"reverse, checkpoint_every={c}", jit(jax.grad(lambda v: objective(v, c)))),
             (f"reverse, checkpoint_every={SEGMENT} (tune's default where the states do "
              f"not fit)", jit(jax.grad(lambda v: objective(v, SEGMENT)))),
             (f"reverse, checkpoint_every={seg} (tune's default here: every step's state "
              f"stored)", jit(jax.grad(lambda v: objective(v, seg)))),
             ("forward mode (jacfwd)", jit(jax.jacfwd(lambda v: objective(v, 0))))]
    if quick:  # reverse mode compiles in ~20 s; the quick run checks forward mode only
        modes = [modes[0], modes[-1]]
    out, rows, comps = [], [], {}
    for name, f in modes:
        comps[name], tc = compile_timed(f, x)
        ma = comps[name].memory_analysis()
        temp = getattr(ma, "temp_size_in_bytes", None) if ma is not None else None
        out.append(dict(mode=name, batch=b, n_steps=n, compile_s=tc, temp_bytes=temp))
    # the modes in turn, so that each ratio compares calls made seconds apart
    best, results, rounds = round_robin(comps, x, reps=max(reps, 5))
    spread = ratio_spread(rounds, modes[0][0])
    for r in out:
        r["run_s"] = best[r["mode"]]
        r["over_forward_rounds"] = list(spread[r["mode"]])
    results = {k: np.asarray(v) for k, v in results.items()}
    t_fwd = out[0]["run_s"]
    # all modes must give the same gradient, and it must match a central difference
    grads = [v for k, v in results.items() if k != "forward (value)"]
    fval = modes[0][1]
    h = 1e-2
    fd = np.array([(fval(x.at[i].add(h)) - fval(x.at[i].add(-h))) / (2 * h)
                   for i in range(x.size)])
    scale = np.abs(fd).max()
    agree = all(np.allclose(gv, fd, rtol=5e-2, atol=5e-3 * scale) for gv in grads) \
        and all(np.allclose(gv, grads[0], rtol=1e-3, atol=1e-5 * scale) for gv in grads)
    for r in out:
        r["over_forward"] = r["run_s"] / t_fwd
        rows.append([r["mode"], g(r["compile_s"]), g(r["run_s"]), g(r["over_forward"]),
                     span(r["over_forward_rounds"]),
                     f"{r['temp_bytes'] / 2**20:.2f}" if r["temp_bytes"] is not None else "-"])
    table(f"Gradient of the tuning objective (float32, batch {b}, {n * DT:g} s, 4 gains; "
          f"the modes timed in turn, {max(reps, 5)} rounds)",
          ["mode", "compile s", "run s", "x forward", "x forward per round", "temp MiB"],
          rows)
    print(f"  gradients of all modes agree: {agree}")
    return dict(rows=out, gradients_agree=bool(agree), central_difference=fd.tolist(),
                gradient={k: v.tolist() for k, v in results.items()})


def realistic_rows(quick, reps, host_devices):
    """``realistic_scenario()`` (docs/model.md §11: 1 kHz digital controller, 50 Hz camera
    with 20 ms latency, noise, quantisation, field of view, torque limits, friction) against
    the ideal loop at the same batch and horizon, float32; run-steps counted per plant step.
    Also its gradient cost (forward-mode jacfwd of the ISE over 2 gains vs the forward pass)."""
    b = 256 if quick else 4096  # (quick: the ideal loop's program is the throughput row's)
    n = 100 if quick else 2000
    sc = jaxvs.realistic_scenario(duration=round(n * DT, 9), dtype="float32")
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(b))

    def fn(devices):
        def run(s, k):
            r = jaxvs.simulate(s, save_every=0, key=k)
            return r.final.flat(), r.metrics
        f = jax.vmap(run)
        if devices:
            from jax.sharding import Mesh
            from jax.sharding import PartitionSpec as P
            f = jax.shard_map(f, mesh=Mesh(np.array(devices), ("batch",)),
                              in_specs=(P("batch"), P("batch")), out_specs=P("batch"),
                              check_vma=False)
        return jax.jit(f, compiler_options=jaxvs.compiler_options())

    forms = [("1 device", None)]
    if host_devices and len(host_devices) > 1 and b % len(host_devices) == 0 and not quick:
        forms.append((f"sharded x{len(host_devices)}", host_devices))  # quick: 1 device
    out, rows = [], []
    batch = batched(sc, b)
    for form, devs in forms:
        c, tc = compile_timed(fn(devs), batch, keys)
        tr, (flat, m) = best_time(c, batch, keys, reps=reps)
        ci, tci = compiled_forward("float32", b, n, devs)
        tri, _ = best_time(ci, batched(scenario("float32", n), b), reps=reps)
        rec = dict(batch=b, n_steps=n, form=form, compile_s=tc, run_s=tr,
                   run_steps_per_s=b * n / tr, ideal_run_steps_per_s=b * n / tri,
                   realistic_over_ideal_time=tr / tri,
                   n_failed=int(np.sum(np.asarray(m.status) != 0)))
        out.append(rec)
        rows.append([form, b, n, g(tc), g(tr), f"{b * n / tr:.3e}", f"{b * n / tri:.3e}",
                     g(tr / tri)])
        print(f"  ... realistic batch {b} {form}: {b * n / tr:.3e} run-steps/s", flush=True)
    table("realistic_scenario() against the ideal loop (float32, per plant step)",
          ["form", "batch", "steps", "compile s", "run s", "run-steps/s", "ideal run-steps/s",
           "time / ideal"], rows)

    gb, gn = (4, 50) if quick else (64, 1000)
    sg = jaxvs.realistic_scenario(duration=round(gn * DT, 9), dtype="float32")
    gk = keys[:gb]

    def ise(logk):
        s = sg.replace(controller=sg.controller.replace(K=jnp.diag(jnp.exp(logk))))
        return jnp.mean(jax.vmap(lambda k: jaxvs.simulate(s, save_every=0, key=k).metrics.ise)(
            gk))

    x = jnp.log(jnp.array([100.0, 100.0], jnp.float32))
    grad_rows = []
    jit = functools.partial(jax.jit, compiler_options=jaxvs.compiler_options())
    comps = {}
    for name, f in (("forward (value)", jit(ise)), ("jacfwd, 2 tangents", jit(
            jax.jacfwd(ise)))):
        comps[name], tc = compile_timed(f, x)
        grad_rows.append(dict(mode=name, batch=gb, n_steps=gn, compile_s=tc))
    best, vals, rounds = round_robin(comps, x, reps=max(reps, 5))
    spread = ratio_spread(rounds, "forward (value)")
    for r in grad_rows:
        r["run_s"] = best[r["mode"]]
        r["finite"] = bool(np.all(np.isfinite(np.asarray(vals[r["mode"]]))))
        r["over_forward"] = r["run_s"] / grad_rows[0]["run_s"]
        r["over_forward_rounds"] = list(spread[r["mode"]])
    table(f"Gradient under realistic_scenario() (float32, batch {gb}, {gn * DT:g} s; timed "
          f"in turn, {max(reps, 5)} rounds)",
          ["mode", "compile s", "run s", "x forward", "x forward per round", "finite"],
          [[r["mode"], g(r["compile_s"]), g(r["run_s"]), g(r["over_forward"]),
            span(r["over_forward_rounds"]), r["finite"]]
           for r in grad_rows])
    return dict(forward=out, gradient=grad_rows)


def three_link_rows(quick, reps, host_devices):
    """:func:`jaxvs.three_link_scenario` (docs/model.md §14: a planar 3-link arm, two feature
    points and the least-squares law, 9 parameters), forward, float32, every leaf batched,
    against the paper's arm at the same batch and horizon: run-steps/s and the ratio per
    step. Sharded over the host devices like the realistic rows."""
    b = 256 if quick else 4096
    n = 100 if quick else 2000
    sc = jaxvs.three_link_scenario(duration=round(n * DT, 9), dtype="float32")
    forms = [("1 device", None)]
    if host_devices and len(host_devices) > 1 and b % len(host_devices) == 0 and not quick:
        forms.append((f"sharded x{len(host_devices)}", host_devices))  # quick: 1 device
    out, rows = [], []
    batch = batched(sc, b)
    for form, devs in forms:
        c, tc = compile_timed(forward_fn(devs), batch)
        tr, (flat, m) = best_time(c, batch, reps=reps)
        ci, _ = compiled_forward("float32", b, n, devs)
        tri, _ = best_time(ci, batched(scenario("float32", n), b), reps=reps)
        xf = final_np(flat)
        rec = dict(batch=b, n_steps=n, form=form, compile_s=tc, run_s=tr,
                   run_steps_per_s=b * n / tr, paper_run_steps_per_s=b * n / tri,
                   three_link_over_paper_time=tr / tri,
                   n_failed=int(np.sum(np.asarray(m.status) != 0)),
                   finite=bool(np.all(np.isfinite(xf))), **hlo_stats(c))
        out.append(rec)
        rows.append([form, b, n, g(tc), g(tr), f"{b * n / tr:.3e}", f"{b * n / tri:.3e}",
                     g(tr / tri)])
        print(f"  ... three_link batch {b} {form}: {b * n / tr:.3e} run-steps/s", flush=True)
    table("three_link_scenario() against the paper's arm (float32, per plant step)",
          ["form", "batch", "steps", "compile s", "run s", "run-steps/s", "paper run-steps/s",
           "time / paper"], rows)
    return out


def scaling(quick, reps):
    """Time and temporary memory against the horizon (batch 1024, float32, no trajectory)."""
    b = 256 if quick else 1024
    horizons = [50, 100] if quick else [250, 500, 1000, 2000, 4000]
    out, rows = [], []
    for n in horizons:
        sc = batched(scenario("float32", n), b)
        c, tc = compiled_forward("float32", b, n)
        tr, _ = best_time(c, sc, reps=reps)
        ma = c.memory_analysis()
        temp = getattr(ma, "temp_size_in_bytes", None) if ma is not None else None
        out.append(dict(batch=b, n_steps=n, compile_s=tc, run_s=tr, us_per_step=1e6 * tr / n,
                        temp_bytes=temp))
        rows.append([n, g(tc), g(tr), g(1e6 * tr / n), f"{temp / 2**20:.2f}" if temp else "-"])
    table(f"Scaling with the horizon (float32, batch {b}; batch scaling: see throughput)",
          ["steps", "compile s", "run s", "us/step", "temp MiB"], rows)
    return out


def pytest_counts(text):
    """``{"passed": 790, "failed": 1, ...}`` from the last summary line of pytest's output
    (``"== 1 failed, 790 passed, 3 warnings in 1463.21s (0:24:23) =="`` or, under ``-q``,
    the same without the ``=``)."""
    import re
    lines = [ln for ln in text.splitlines() if re.search(r"\b(passed|failed|error|errors|"
                                                          r"deselected|skipped)\b.* in [0-9.]+s",
                                                          ln)]
    if not lines:
        return {}
    return {k if k != "error" else "errors": int(n)
            for n, k in re.findall(r"(\d+) ([a-z]+)", lines[-1].split(" in ")[0])}


def suite_time(argv, cwd):
    """Wall time (s), return code and pytest's counts of the command ``argv`` run from
    ``cwd`` in a fresh process (the environment before this process set its XLA flags)."""
    env = dict(ENV0)
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    return dict(command=" ".join(argv[1:] if argv[0] == sys.executable else argv),
                wall_s=wall, returncode=proc.returncode, counts=pytest_counts(proc.stdout),
                tail=proc.stdout[-2000:] if proc.returncode else "")


def suite_rows():
    """The README's test command and the quick loop, timed (module docstring)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    git = lambda *a: subprocess.run(["git", *a], cwd=root, capture_output=True,  # noqa: E731
                                    text=True).stdout.strip()
    rows = []
    for name, extra in (("full suite (README)", []), ("quick loop", ["-m", "not slow"])):
        print(f"  timing {name}: python -m pytest {' '.join(extra)}".rstrip(), flush=True)
        r = suite_time([sys.executable, "-m", "pytest", *extra], root)
        r["name"] = name
        rows.append(r)
    table("Test suite (wall time, this machine)", ["run", "command", "s", "min", "passed",
                                                    "failed"],
          [[r["name"], r["command"], g(r["wall_s"]), f"{r['wall_s'] / 60:.1f}",
            r["counts"].get("passed", 0), r["counts"].get("failed", 0)
            + r["counts"].get("errors", 0)] for r in rows])
    return dict(commit=git("rev-parse", "HEAD"), dirty=bool(git("status", "--porcelain")),
                rows=rows)


def main():
    args = ARGS
    reps = args.reps or (2 if args.quick else 3)
    t_start = time.perf_counter()
    devs = jax.devices()
    host = devs if jax.default_backend() == "cpu" else None
    info = dict(backend=jax.default_backend(), devices=[str(d) for d in devs],
                device_kind=devs[0].device_kind, jax=jax.__version__, jaxlib=_version("jaxlib"),
                numpy=np.__version__, cores=CORES, cpu_count=os.cpu_count(),
                xla_flags=os.environ.get("XLA_FLAGS", ""), quick=args.quick, reps=reps,
                load_average=os.getloadavg() if hasattr(os, "getloadavg") else None,
                time_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    print(f"jaxvs benchmark: backend {info['backend']} ({info['device_kind']}), "
          f"{len(devs)} device(s), jax {jax.__version__}, {CORES} usable cores, "
          f"XLA_FLAGS='{info['xla_flags']}', load average {info['load_average']}")
    res = dict(info=info)
    res["correctness"] = check_correctness(args.quick)
    res["forward"] = forward_throughput(args.quick, reps, args.max_batch, host)
    res["numpy"] = numpy_baseline(args.quick, reps, res["forward"])
    res["c_reference"] = c_reference(args.quick, reps)
    res["scipy"] = scipy_baseline(args.quick, res["forward"])
    res["gradient"] = gradient_cost(args.quick, reps)
    res["scaling"] = scaling(args.quick, reps)
    res["realistic"] = realistic_rows(args.quick, reps, host)
    res["three_link"] = three_link_rows(args.quick, reps, host)
    if args.suite:
        res["suite"] = suite_rows()
    res["all_agree"] = bool(
        all(v["agree"] for v in res["correctness"].values())
        and all(r["batch_agrees_with_single_run"] for r in res["forward"])
        and all(r["agree"] for r in res["numpy"]) and all(r["agree"] for r in res["scipy"])
        and all(r["agree"] for r in res["c_reference"]["rows"])
        and res["gradient"]["gradients_agree"]
        and all(r["finite"] for r in res["realistic"]["gradient"])
        and all(r["finite"] for r in res["three_link"]))
    res["total_s"] = time.perf_counter() - t_start
    out = output_path(args)
    if out is not None:
        write_json(out, res)
    suite_ok = all(r["returncode"] == 0 for r in res.get("suite", {}).get("rows", []))
    print(f"\nall implementations agree: {res['all_agree']}; "
          + ("" if "suite" not in res else f"the test suite passed: {suite_ok}; ")
          + f"total {res['total_s']:.0f} s; "
          + (f"wrote {out}" if out else "no JSON written (--quick without --out)"))
    return 0 if res["all_agree"] and suite_ok else 1


def _version(name):
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version(name)
    except PackageNotFoundError:
        return None


if __name__ == "__main__":
    sys.exit(main())
