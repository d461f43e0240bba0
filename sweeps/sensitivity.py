#!/usr/bin/env python
"""Which uncertainty matters: global Sobol' indices and exact local sensitivities of the
study metrics (jaxvs.analysis.sensitivity), on the paper scenario and on the realistic preset.

For each preset: the Sobol' first-order and total indices (scipy.stats.sobol_indices,
Saltelli 2010, with BCa bootstrap intervals) of ise, effort, zone_penalty, max_err,
min_clearance, max_tau, param_error and failed (status != 0) with respect to every scalar
uncertain quantity, from --runs base samples (a power of two; --runs x (d + 2) closed-loop
runs); per-run exact gradients of the metrics (jax.jacfwd through simulate, vmapped) on a
Monte Carlo sample of --runs runs (--design), ranked by mean |d metric/dx| x std(x) and
compared with the Sobol' ranking (Spearman); and the quantities that separate failed from
healthy runs (two-sample KS statistic, with the start clearance as a derived quantity).
A failed run's metric values are the worst end of the range of the first Sobol' matrix's
healthy runs (healthy values are kept as they are); starts are kept outside the obstacle's
zone as in the Monte Carlo studies (--free-starts: as drawn); see
jaxvs/analysis/sensitivity.py.

Presets: "paper" is jaxvs.paper_scenario() under jaxvs.studies.default_model(); "realistic"
is jaxvs.realistic_scenario() (1 kHz digital control, 50 Hz camera, 20 ms latency, 0.5 px
noise, quantisation, field of view, torque limits, friction) under the default model plus
joint friction +-50 % (the sensor timing stays fixed: latency and frame period must remain
multiples of the control period), with the velocity filter retuned to the camera
(--realistic-filter; the preset's own b0 = 4e4, b1 = 400 lose the object in every run at
about 2 s).

Writes into --out: summary.json ("sobol", "gradient_ranking", "rank_agreement",
"failure_drivers" per preset; config, seed, version, timings and host facts under
"run_info"), samples_<preset>.npz (the quantities and metrics of the Sobol' A and B runs;
the gradient sample's quantities, metrics, Jacobians and status), sensitivity_<preset>.png
(Sobol' indices with intervals) and gradient_<preset>.png (gradient ranking beside the total
indices).

    python sweeps/sensitivity.py --out results/sensitivity           # 128 samples x 8 s
    python sweeps/sensitivity.py --out results/sens256 --runs 256 --seed 0
    python sweeps/sensitivity.py --out results/sens_paper --preset paper --duration 20
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (SEED_MAX, check_args, integer, nonnegative, number,  # noqa: E402
                     positive, prepare_out, script_errors, seed, start)

PRESETS = ("paper", "realistic")
PLOT_METRICS = ("ise", "max_err", "min_clearance", "effort", "param_error", "failed",
                "log_ise", "log_max_err", "zone_penalty")
FRICTION_PERCENT = 50.0


def build_parser():
    p = argparse.ArgumentParser(prog="sensitivity.py", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/sensitivity",
                   help="output folder of its own (new, empty or an earlier run's), created "
                        "if needed; must be writable; locked while the command runs "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=seed, default=0,
                   help=f"seed of the Sobol' design, the bootstrap, the Monte Carlo sample and "
                        f"the pixel noise, 0 to {SEED_MAX} (default: 0)")
    p.add_argument("--runs", type=integer(2), default=128,
                   help="Sobol' base samples n, a power of two: n (d + 2) runs per preset; "
                        "also the size of the gradient sample (default: %(default)s)")
    p.add_argument("--duration", type=positive, default=8.0,
                   help="simulated time per run, s (default: 8 s, the first obstacle pass "
                        "and the start of the second lap; the paper runs 20 s)")
    p.add_argument("--dt", type=positive, default=1e-3, help="RK4 step, s (default: 1e-3)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="simulation precision (default: float32)")
    p.add_argument("--design", choices=("random", "lhs", "sobol"), default="sobol",
                   help="sampling design of the gradient sample: keyed random draws, Latin "
                        "hypercube or scrambled Sobol' (default: sobol)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", choices=(*PRESETS, "both"), default="both",
                   help="which scenario(s) to analyse (default: both)")
    g.add_argument("--realistic", action="store_const", const="realistic", dest="preset",
                   help="the realistic preset only (same as --preset realistic)")
    p.add_argument("--realistic-filter", default="2500,100", metavar="B0,B1",
                   help="velocity-filter gains b0 (1/s^2), b1 (1/s) of the realistic preset "
                        "(default: 2500,100, a double pole at -50 rad/s; 40000,400 keeps the "
                        "preset's own)")
    p.add_argument("--free-starts", action="store_true",
                   help="Sobol' runs start as drawn, also inside the obstacle's r-zone (default: "
                        "starts kept outside it, as in the Monte Carlo studies)")
    p.add_argument("--spread", type=nonnegative, default=1.0,
                   help="scale every spread of the uncertainty models (default: 1)")
    p.add_argument("--confidence", type=number(0, strict=True), default=0.95,
                   help="confidence level of the bootstrap intervals (default: 0.95)")
    p.add_argument("--resamples", type=integer(2), default=999,
                   help="bootstrap resamples (default: 999)")
    p.add_argument("--chunk", type=integer(1), default=128,
                   help="runs per compiled call of the Sobol' runs (default: %(default)s)")
    p.add_argument("--jac-chunk", type=integer(1), default=64,
                   help="runs per compiled call of the gradient runs (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--host-devices", type=integer(1), default=os.cpu_count() or 1, metavar="N",
                   help="on a CPU, split the batch over N host devices (ignored on "
                        "accelerators and when XLA_FLAGS sets the count) (default: the number "
                        "of cores, %(default)s)")
    p.set_defaults(distributed=False)  # one process (start() reads it)
    return p


def parse(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    args.presets = PRESETS if args.preset == "both" else (args.preset,)
    check_args(p, args, _problems(args))
    return args


def _problems(args):
    """The checks across options (``(bad, message)``, for ``_common.check_args``); parses
    --realistic-filter into ``args.filter``."""
    n = args.runs
    problems = [(n & (n - 1) != 0,
                 f"argument --runs: must be a power of two >= 2 (Sobol' balance), got {n}"),
                (args.confidence >= 1,
                 f"argument --confidence: must lie in (0, 1), got {args.confidence:g}")]
    args.filter = None
    try:
        b0, b1 = (float(v) for v in args.realistic_filter.split(","))
    except ValueError:
        problems.append((True, f"argument --realistic-filter: must be B0,B1 (two numbers), "
                               f"got {args.realistic_filter!r}"))
    else:
        problems.append((not (np.isfinite(b0) and np.isfinite(b1) and b0 > 0 and b1 > 0),
                         f"argument --realistic-filter: the gains must be positive finite "
                         f"numbers, got {args.realistic_filter!r}"))
        args.filter = (b0, b1)
    return problems


def setups(args):
    """``{preset: (base scenario, uncertainty model, description)}``."""
    import jaxvs
    from jaxvs import studies
    from jaxvs.studies.uncertainty import Uniform, UncertaintyModel

    common = dict(duration=args.duration, dt=args.dt, dtype=args.dtype)
    out = {}
    for name in args.presets:
        try:  # the options' scenario of each preset, validated (named by the options)
            (jaxvs.paper_scenario if name == "paper" else jaxvs.realistic_scenario)(**common)
        except jaxvs.ScenarioError as exc:
            raise jaxvs.ScenarioError(f"--duration/--dt ({name} preset): {exc}") from exc
        model = studies.default_model(args.spread)
        if name == "paper":
            base = jaxvs.paper_scenario(**common)
            text = "jaxvs.paper_scenario() under jaxvs.studies.default_model()"
        else:
            sc = jaxvs.realistic_scenario()
            b0, b1 = args.filter
            base = jaxvs.realistic_scenario(
                **common, gains=sc.gains.replace(b0=np.float64(b0), b1=np.float64(b1)))
            s = FRICTION_PERCENT * args.spread
            model = UncertaintyModel({**model.dists,
                                      "plant.friction_viscous": Uniform(s),
                                      "plant.friction_coulomb": Uniform(s)},
                                     start_margin=model.start_margin)
            text = (f"jaxvs.realistic_scenario() with b0={b0:g}, b1={b1:g}, under the default "
                    f"model plus joint friction (viscous and Coulomb) +-{s:g} %")
        out[name] = (base, model, text)
    return out


def with_design(model, design, n):
    import dataclasses

    return (model if design == "random"
            else dataclasses.replace(model, design=design, n_design=int(n)))


def analyse(name, base, model, args):
    """Both analyses of one preset; returns the summary block and the result objects."""
    from jaxvs.analysis import sensitivity as sens

    progress = not args.no_progress
    t0 = time.perf_counter()
    sob = sens.sobol_study(base, model, args.runs, seed=args.seed, chunk=args.chunk,
                           condition_starts=not args.free_starts, confidence=args.confidence,
                           n_resamples=args.resamples, progress=progress)
    t1 = time.perf_counter()
    mc_model = with_design(model, args.design, args.runs)
    loc = sens.local_sensitivities(base, mc_model, args.runs, seed=args.seed,
                                   chunk=args.jac_chunk, progress=progress)
    t2 = time.perf_counter()
    from jaxvs.studies import MonteCarlo
    from jaxvs.model.workspace import start_clearance

    labels = sob.indices.inputs + ["start_clearance (derived, m)"]
    x_ab, clr_ab, met = sob.samples
    clr_mc = start_clearance(MonteCarlo(base, mc_model, args.seed).build(np.arange(args.runs)))
    starts = "starts kept outside the zone" if sob.conditioned else "starts as drawn"
    drivers = {
        "sobol_A_B": {"sample": f"the {x_ab.shape[0]} independent points of the Sobol' A and "
                                f"B matrices ({starts})",
                      **sens.failure_drivers(np.column_stack([x_ab, clr_ab]),
                                             np.asarray(met["status"]) != 0, labels)},
        "monte_carlo": {"sample": f"the {args.runs}-run gradient sample ({args.design} design, "
                                  f"starts outside the zone)",
                        **sens.failure_drivers(np.column_stack([loc.x, clr_mc]), ~loc.healthy,
                                               labels)},
    }
    idx = sob.indices
    block_sobol = {
        "estimator": "scipy.stats.sobol_indices (Saltelli 2010), BCa bootstrap "
                     "(SobolResult.bootstrap)",
        "n": idx.n, "dimensions": len(labels), "evaluations": idx.n_evaluations,
        "confidence": idx.confidence, "n_resamples": idx.n_resamples,
        "starts_conditioned": sob.conditioned,
        "calls": sob.calls, "healthy_range_of_A": sob.bounds,
        "healthy_values_outside": sob.outside, "censored_healthy_values": sob.censored,
        "dropped_metrics": sob.dropped, "noise_share": sob.noise_share,
        "indices": idx.table(),
        "top_total": {m: [{"quantity": q, **idx.table()[m][q]} for q in idx.ranking(m)[:5]]
                      for m in idx.outputs},
    }
    block_grad = {"design": args.design, "runs": args.runs,
                  "healthy_runs": int(loc.healthy.sum()),
                  "importance": "mean over healthy runs of |d metric / d x| * std(x), "
                                "metric units",
                  "metrics": {**loc.ranking(),
                              **{k: v for k, v in loc.ranking(log=True).items()
                                 if k in sens.LOG_METRICS}}}
    agree = sens.compare_rankings(idx, loc)
    t3 = time.perf_counter()
    timings = {"sobol_s": t1 - t0, "gradient_s": t2 - t1, "post_s": t3 - t2,
               "sobol_runs": idx.n_evaluations + (idx.n if sob.noise_share is not None else 0),
               "gradient_runs": args.runs}
    arrays = dict(quantities=np.array(sob.indices.inputs), sobol_x=x_ab,
                  sobol_start_clearance=clr_ab, **{f"sobol_{k}": v for k, v in met.items()},
                  grad_metrics=np.array(loc.metrics), grad_x=loc.x, grad_values=loc.values,
                  grad_jac=loc.jac, grad_status=loc.status, grad_start_clearance=clr_mc)
    return dict(sobol=block_sobol, gradient_ranking=block_grad, rank_agreement=agree,
                failure_drivers=drivers, timings=timings), sob, loc, arrays


def sobol_figure(idx, title, metrics=PLOT_METRICS):
    """Bars of S1 and ST per quantity with their intervals, one panel per metric."""
    from matplotlib.figure import Figure

    metrics = [m for m in metrics if m in idx.outputs]
    d = len(idx.inputs)
    ncol = min(3, len(metrics))
    nrow = -(-len(metrics) // ncol)
    fig = Figure(figsize=(5.2 * ncol, 0.22 * d * nrow + 1.2 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False, sharey=True)
    y = np.arange(d)
    for k, m in enumerate(metrics):
        ax = axes[k // ncol][k % ncol]
        i = idx.outputs.index(m)
        for off, val, lo, hi, lab, col in (
                (-0.2, idx.first_order[i], idx.first_low[i], idx.first_high[i], "S1 (first order)",
                 "tab:blue"),
                (0.2, idx.total_order[i], idx.total_low[i], idx.total_high[i], "ST (total)",
                 "tab:orange")):
            err = np.abs(np.stack([val - lo, hi - val]))  # NaN (no interval): no bar
            ax.barh(y + off, val, height=0.4, color=col, label=lab,
                    xerr=np.nan_to_num(err), error_kw=dict(lw=0.8, capsize=1.5))
        ax.axvline(0, color="k", lw=0.5)
        ax.set_title(m)
        ax.set_xlabel("Sobol' index")
        ax.grid(axis="x", alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_yticks(y, idx.inputs, fontsize=7)
        ax.invert_yaxis()
    for k in range(len(metrics), nrow * ncol):
        axes[k // ncol][k % ncol].set_visible(False)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{title}: Sobol' indices, {idx.confidence:.0%} bootstrap intervals "
                 f"(n = {idx.n}, {idx.n_evaluations} runs)")
    return fig


def gradient_figure(loc, idx, title, metrics=PLOT_METRICS):
    """Share of the gradient importance beside the share of the total Sobol' index."""
    from matplotlib.figure import Figure

    metrics = [m for m in metrics if m.removeprefix("log_") in loc.metrics and m in idx.outputs]
    d = len(loc.inputs)
    imp, imp_log = loc.importance(), loc.importance(log=True)
    ncol = min(3, max(1, len(metrics)))
    nrow = max(1, -(-len(metrics) // ncol))
    fig = Figure(figsize=(5.2 * ncol, 0.22 * d * nrow + 1.2 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False, sharey=True)
    y = np.arange(d)
    for k, m in enumerate(metrics):
        ax = axes[k // ncol][k % ncol]
        g = (imp_log if m.startswith("log_") else imp)[loc.metrics.index(m.removeprefix("log_"))]
        st = np.clip(idx.total_order[idx.outputs.index(m)], 0, None)
        for off, v, lab, col in ((-0.2, g, "gradient  mean|dm/dx| std(x)", "tab:green"),
                                 (0.2, st, "Sobol' ST", "tab:orange")):
            tot = np.nansum(v)
            ax.barh(y + off, np.nan_to_num(v / tot) if tot > 0 else 0 * y, height=0.4,
                    color=col, label=lab)
        ax.set_title(m)
        ax.set_xlabel("share of the metric's total")
        ax.grid(axis="x", alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_yticks(y, loc.inputs, fontsize=7)
        ax.invert_yaxis()
    for k in range(len(metrics), nrow * ncol):
        axes[k // ncol][k % ncol].set_visible(False)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{title}: local (exact gradients, {int(loc.healthy.sum())} healthy of "
                 f"{loc.x.shape[0]} runs) against global ranking")
    return fig


def main(argv=None):
    args = parse(argv)
    start(args)

    import jaxvs
    from jaxvs._io import run_info, savefig, write_json, write_npz

    t0 = time.perf_counter()
    with script_errors(args):
        presets = setups(args)  # builds and validates every scenario and model
        for name, (base, model, _) in presets.items():
            with_design(model, args.design, args.runs).sample(base, args.seed,
                                                              np.arange(min(args.runs, 2)))
        out = prepare_out(args)
        blocks, files = {}, ["summary.json"]
        try:
            for name, (base, model, text) in presets.items():
                block, sob, loc, arrays = analyse(name, base, model, args)
                blocks[name] = {"setup": text, **block}
                write_npz(out / f"samples_{name}.npz", **arrays)
                files.append(f"samples_{name}.npz")
                if not args.no_plots:
                    f1, f2 = f"sensitivity_{name}.png", f"gradient_{name}.png"
                    savefig(sobol_figure(sob.indices, name), out / f1, dpi=110)
                    savefig(gradient_figure(loc, sob.indices, name), out / f2, dpi=110)
                    files += [f1, f2]
                _report(name, block)
        except KeyboardInterrupt:
            print("\ninterrupted: nothing written", file=sys.stderr)
            raise SystemExit(130)

    info = run_info()
    info["command"] = " ".join(["python", "sweeps/sensitivity.py", *sys.argv[1:]])
    info["timings"] = {**{k: v["timings"] for k, v in blocks.items()},
                       "wall_s": time.perf_counter() - t0}
    config = {k: v for k, v in vars(args).items() if k not in ("distributed", "presets")}
    config["presets"] = list(args.presets)
    config["models"] = {k: presets[k][1].describe() for k in presets}
    write_json(out / "summary.json", {
        "study": "sensitivity", "version": jaxvs.__version__, "seed": args.seed,
        "config": config,
        "sobol": {k: v["sobol"] for k, v in blocks.items()},
        "gradient_ranking": {k: v["gradient_ranking"] for k, v in blocks.items()},
        "rank_agreement": {k: v["rank_agreement"] for k, v in blocks.items()},
        "failure_drivers": {k: v["failure_drivers"] for k, v in blocks.items()},
        "setup": {k: v["setup"] for k, v in blocks.items()},
        "files": files, "run_info": info})
    print(f"wrote {out / 'summary.json'}")
    return 0


def _report(name, block):
    s = block["sobol"]
    fails = ", ".join(f"{c['call']} {c['failed']}/{c['runs']}" for c in s["calls"])
    print(f"[{name}] {s['evaluations']} Sobol' runs (failed: {fails}); "
          f"{block['gradient_ranking']['healthy_runs']}/{block['gradient_ranking']['runs']} "
          f"healthy gradient runs")
    for m in ("ise", "log_ise", "max_err", "failed"):
        if m in s["top_total"]:
            top = ", ".join(f"{r['quantity']} {r['ST']:.2f} {_ci(r['ST_ci'])}"
                            for r in s["top_total"][m][:3])
            rho = block["rank_agreement"].get(m, {}).get("rho")
            print(f"  {m}: ST {top}" + (f"; Spearman(ST, gradient) {rho:.2f}" if rho is not None
                                        else ""))


def _ci(ci):
    return "[no interval]" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


if __name__ == "__main__":
    sys.exit(main())
