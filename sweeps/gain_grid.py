#!/usr/bin/env python
"""Gain grid of the paper scenario (jaxvs.studies.gain_grid), optionally crossed with a
Monte Carlo sample at every point.

Axes are NAME=RANGE: NAME one of Lambda, K, Gamma, L (value times identity, or one diagonal
entry as K[0]), Mm, Bb, Kk (both entries, or Kk[1]), b0, b1; RANGE a:b:n (linspace),
log:a:b:n (logspace) or v1,v2,... Failed runs are re-run at dt/F and classed
(controller_divergence, step_limited, started_in_zone, unreachable, not_checked;
jaxvs.studies.failures). Writes into --out: summary.json (best point under the stated
criterion, headline figures and failure classes; host/device facts and timings under
"run_info"), points.csv (every grid point with its metrics and failure-class counts),
runs.csv (every run, with its failure class), gain_grid_heatmap.png
(2-D product grids) or gain_grid_lines.png (1-D grids, --mode one_at_a_time),
study_config.json and chunks/ (resume data).

    python sweeps/gain_grid.py --out results/grid           # Lambda x K, 16 x 16 points
    python sweeps/gain_grid.py --out results/grid_mc --mc-runs 16 --spread 0.5
    python sweeps/gain_grid.py --out results/kk --axis Kk=log:3:300:12 --mc-runs 0
    python sweeps/gain_grid.py --out results/big --axis Lambda=log:2:200:30 \\
        --axis K=log:10:1000:30 --mc-runs 64 --chunk 2048
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (add_common_args, check_args, integer, nonnegative, plural,  # noqa: E402
                     prepare_out, require_complete, scenario, script_errors, start,
                     study_options)

DEFAULT_AXES = ["Lambda=log:2:200:16", "K=log:10:1000:16"]


def build_parser():
    from jaxvs.studies import REPORT_METRICS

    p = argparse.ArgumentParser(prog="gain_grid.py", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, default_out="results/gain_grid", default_chunk=200)
    p.add_argument("--axis", action="append", default=None, metavar="NAME=RANGE",
                   help=f"a grid axis (repeat for more; default: {' '.join(DEFAULT_AXES)})")
    p.add_argument("--mode", choices=("product", "one_at_a_time"), default="product",
                   help="cartesian product of the axes, or each axis alone (default: "
                        "%(default)s)")
    p.add_argument("--mc-runs", type=integer(0), default=0,
                   help="Monte Carlo samples per grid point (the same at every point; 0: the "
                        "nominal scenario only) (default: %(default)s)")
    p.add_argument("--spread", type=nonnegative, default=1.0,
                   help="scale every spread of the uncertainty model (default: %(default)g)")
    p.add_argument("--metric", default="ise", choices=REPORT_METRICS,
                   help="criterion metric: the best point minimises its mean over the point's "
                        "runs, among points with no divergence and no zone entry "
                        "(default: %(default)s)")
    return p


def parse(argv=None):
    from jaxvs.errors import StudyError
    from jaxvs.studies import grid_points, parse_gain_name, parse_range

    p = build_parser()
    args = p.parse_args(argv)
    axes = {}
    for spec in args.axis or DEFAULT_AXES:
        name, sep, rng = spec.partition("=")
        name = name.strip()
        try:
            if not sep:
                raise StudyError(f"must be NAME=RANGE, got {spec!r}")
            parse_gain_name(name)
            if name in axes:
                raise StudyError(f"axis {name} given twice")
            axes[name] = parse_range(rng)
        except StudyError as exc:
            p.error(f"argument --axis: {exc}")
    try:
        grid_points(axes, args.mode)  # axes that set the same entry, non-finite values
    except StudyError as exc:
        p.error(f"argument --axis: {exc}")
    args.axes = axes
    check_args(p, args, [(args.mc_runs == 0 and args.spread != 1.0,
                          "argument --spread: needs --mc-runs >= 1 (the grid runs the nominal "
                          "scenario otherwise)")])
    return args


def _fmt_point(best, names):
    """``Lambda=79.6, K=398``; an axis a one-at-a-time point leaves alone is ``K=base``."""
    out = []
    for a in names:
        v = best[a]
        out.append(f"{a}=base" if v is None or (isinstance(v, float) and math.isnan(v))
                   else f"{a}={v:.4g}")
    return ", ".join(out)


def main(argv=None):
    args = parse(argv)
    is_main = start(args)

    import jaxvs
    from jaxvs import studies

    t0 = time.perf_counter()
    axes = args.axes
    with script_errors(args):
        base = scenario(args)
        try:  # every grid point a valid scenario (NumPy checks, nothing compiled)
            studies.GainGrid(base, axes, args.mode)
        except jaxvs.ScenarioError as exc:
            raise jaxvs.ScenarioError(f"--axis: {exc}") from exc
        model = studies.default_model(args.spread) if args.mc_runs else None
        out = prepare_out(args)
        grid, res = studies.gain_grid(base, axes, mode=args.mode, model=model,
                                      mc_runs=args.mc_runs, **study_options(args))
        require_complete(res)
        # Every process takes part in the step checks (studies over all devices); process 0
        # alone writes.
        failures = studies.check_failures(grid, res, factor=args.check_step, chunk=args.chunk,
                                          progress=not args.no_progress)
        table = studies.grid_table(grid, res, zone_margin=args.zone_margin, failures=failures)
        best = studies.best_point(table, metric=args.metric)
        check = None
        if args.check_step:  # the failed runs (above) and the best point
            check = _step_check(studies, grid, table, best, failures, args)
        if not is_main:
            return 0
        _write(args, out, axes, grid, res, failures, table, best, check, t0)
    return 0


def _write(args, out, axes, grid, res, failures, table, best, check, t0):
    from jaxvs import studies
    from jaxvs.plots import studies as study_plots
    from jaxvs._io import run_info, savefig, write_json, write_text

    criterion = (f"lowest mean {args.metric} over the point's runs among points with no "
                 f"diverged run and no zone entry (min clearance >= r - {args.zone_margin} m)")
    write_text(out / "points.csv", studies.table_csv(table))
    runs = studies.runs_table(res, failures=failures)
    p, j = np.divmod(runs["run"], grid.runs_per_point)
    runs = {"run": runs.pop("run"), "point": p, "sample": j,
            **{a: v[p] for a, v in grid.points.items()}, **runs}
    write_text(out / "runs.csv", studies.table_csv(runs))
    files = ["summary.json", "points.csv", "runs.csv", "study_config.json"]
    names = list(axes)
    if not args.no_plots:
        if len(names) == 2 and args.mode == "product":
            savefig(study_plots.grid_heatmap(table, names[0], names[1], f"mean_{args.metric}",
                                             best=best), out / "gain_grid_heatmap.png", dpi=110)
            savefig(study_plots.grid_heatmap(table, names[0], names[1], "worst_max_err",
                                             best=best), out / "gain_grid_heatmap_max_err.png",
                    dpi=110)
            files += ["gain_grid_heatmap.png", "gain_grid_heatmap_max_err.png"]
        else:
            savefig(study_plots.grid_lines(table, names), out / "gain_grid_lines.png", dpi=110)
            files.append("gain_grid_lines.png")

    if check is not None:
        if check["diverged_points"]:
            ok = check["diverged_points_ok_at_fine_step"]
            print(f"step check: of the {plural(check['diverged_points'], 'point')} with a run "
                  f"that failed at dt = {args.dt:g} s, {ok} {'has' if ok == 1 else 'have'} "
                  f"no failed run at dt/{args.check_step} (integrator-limited)")
        if best is not None:
            fine = check["best_metric_fine"]
            print(f"step check: best point mean {args.metric} {check['best_metric_dt']:.4g} at "
                  f"dt, {'n/a' if fine is None else format(fine, '.4g')} at "
                  f"dt/{args.check_step}")

    all_runs = studies.summarize(res.metrics, zone_margin=args.zone_margin, failures=failures)
    info = run_info()
    info["command"] = " ".join(["python", "sweeps/gain_grid.py", *sys.argv[1:]])
    info["timings"] = {**res.timings, "wall_s": time.perf_counter() - t0,
                       "chunks_loaded": res.chunks_loaded, "chunks_run": res.chunks_run}
    info["chunks_set_aside"] = res.set_aside
    write_json(out / "summary.json", {
        "study": "gain_grid", "config": res.config, "axes": {k: v for k, v in axes.items()},
        "mode": args.mode, "mc_runs_per_point": args.mc_runs, "n_points": grid.n_points,
        "n_runs": grid.n_runs, "criterion": criterion, "best_point": best,
        "n_points_with_divergence": int((table["frac_diverged"] > 0).sum()),
        "n_points_with_zone_entry": int((table["frac_zone_entered"] > 0).sum()),
        "n_points_with_controller_divergence": int((table["n_controller_divergence"] > 0).sum()),
        "step_check": check,
        "failure_classes": all_runs["failure_classes"],
        "started_in_zone": all_runs["started_in_zone"],
        "all_runs": {k: all_runs[k] for k in ("frac_diverged", "frac_controller_divergence",
                                              "step_checked", "diverged_reasons",
                                              "frac_zone_entered", "metrics_unavailable")},
        "files": files, "run_info": info})
    n_div = int((table["frac_diverged"] > 0).sum())
    if best is None:
        print(f"{plural(grid.n_points, 'point')}: no point meets the criterion ({criterion}); "
              f"wrote {out}")
    else:
        print(f"{plural(grid.n_points, 'point')} x {plural(grid.runs_per_point, 'run')}; best "
              f"({_fmt_point(best, names)}): mean {args.metric} "
              f"{best['mean_' + args.metric]:.4g}; {plural(n_div, 'point')} with divergence; "
              f"wrote {out}")


def _step_check(studies, grid, table, best, failures, args):
    """Points whose failed runs all run at dt / --check-step, and the best point's runs
    re-run at dt / --check-step (a study: every process takes part)."""
    diverged = np.flatnonzero(table["frac_diverged"] > 0)
    classes = failures.classes.reshape(grid.n_points, grid.runs_per_point)
    limited = [p for p in diverged
               if np.all((classes[p] == "ok") | (classes[p] == "step_limited"))]
    out = {"factor": args.check_step, "dt_fine": args.dt / args.check_step,
           "diverged_points": int(diverged.size),
           "diverged_points_ok_at_fine_step": len(limited)}
    if best is not None:
        runs = best["point"] * grid.runs_per_point + np.arange(grid.runs_per_point)
        m = studies.step_check(grid, runs, factor=args.check_step, chunk=args.chunk,
                               progress=not args.no_progress)
        v = np.asarray(m[args.metric], np.float64)
        v = v[np.isfinite(v)]
        out["best_metric_dt"] = float(best[f"mean_{args.metric}"])
        out["best_metric_fine"] = float(np.mean(v)) if v.size else None
        out["best_diverged_at_fine_step"] = bool(np.any(np.asarray(m["status"]) != 0))
    return out


if __name__ == "__main__":
    sys.exit(main())
