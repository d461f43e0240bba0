#!/usr/bin/env python
"""Gain grid of a scenario preset (jaxvs.studies.gain_grid), optionally crossed with a
Monte Carlo sample at every point.

Axes are NAME=RANGE: NAME one of Lambda, K, Gamma, L (value times identity, or one diagonal
entry as K[0]), Mm, Bb, Kk (both entries, or Kk[1]), b0, b1, a leaf of the control law by its
dotted name (controller.K, controller.Lambda[1]), or a dotted field of the
scenario (sensor.latency, actuator.tau_max[0]; on a planar arm, --scenario three_link,
plant.m[2] for the mass of link 3, plant.m for every link, K[2], Gamma[8]); RANGE a:b:n
(linspace), log:a:b:n (logspace) or v1,v2,... Failed runs are re-run at dt/F and classed
(controller_divergence, step_limited, started_in_zone, unreachable, not_checked;
jaxvs.studies.failures). Writes into --out: summary.json (best point under the stated
criterion, headline figures and failure classes; host/device facts and timings under
"run_info"), points.csv (every grid point with its metrics and failure-class counts),
runs.csv (every run, with its failure class), results.nc (the runs as a labelled xarray
dataset, one dimension per axis, netCDF: written when xarray is installed, pip install -e
'.[xarray]'), gain_grid_heatmap.png
(2-D product grids) or gain_grid_lines.png (1-D grids, --mode one_at_a_time),
study_config.json and chunks/ (resume data).

    python sweeps/gain_grid.py --out results/grid           # Lambda x K, 16 x 16 points
    python sweeps/gain_grid.py --out results/grid_mc --mc-runs 16 --spread 0.5
    python sweeps/gain_grid.py --out results/kk --axis Kk=log:3:300:12 --mc-runs 0
    python sweeps/gain_grid.py --out results/big --axis Lambda=log:2:200:30 \\
        --axis K=log:10:1000:30 --mc-runs 64 --chunk 2048
    python sweeps/gain_grid.py --out results/grid_held --scenario realistic \\
        --control-update rk4_held --axis b0=log:400:40000:8 --axis b1=log:40:400:8
    python sweeps/gain_grid.py --out results/grid3 --scenario three_link \\
        --axis Lambda=log:7.5:60:4 --axis K=log:25:200:4
"""

import sys
import time

import jaxvs
from jaxvs import studies
from jaxvs.cli import args as cli
from jaxvs.presets import ARM_SCENARIOS
from jaxvs.studies import reports

DEFAULT_AXES = ["Lambda=log:2:200:16", "K=log:10:1000:16"]


def build_parser():
    p = cli.parser("gain_grid.py", __doc__, out="results/gain_grid", chunk=200,
                   scenarios=("paper", "realistic", "contour", "wall", "pattern", "three_link"),
                   options=(*cli.STUDY, "control-update"))
    p.add_argument("--axis", action="append", default=None, metavar="NAME=RANGE",
                   help=f"a grid axis (repeat for more; default: {' '.join(DEFAULT_AXES)})")
    p.add_argument("--mode", choices=("product", "one_at_a_time"), default="product",
                   help="cartesian product of the axes, or each axis alone (default: "
                        "%(default)s)")
    p.add_argument("--mc-runs", type=cli.runs(0), default=0,
                   help="Monte Carlo samples per grid point (the same at every point; 0: the "
                        "nominal scenario only) (default: %(default)s)")
    p.add_argument("--spread", type=cli.nonnegative, default=1.0,
                   help="scale every spread of the uncertainty model (default: %(default)g)")
    p.add_argument("--metric", default="ise", choices=studies.REPORT_METRICS,
                   help="criterion metric: the best point minimises its mean over the point's "
                        "runs, among points with no divergence and no zone entry "
                        "(default: %(default)s)")
    return p


def checks(a):
    try:  # names, ranges, axes that set the same entry, non-finite values (a planar arm's
        # names and sizes: against the scenario once it is built, in main)
        a.axes = studies.parse_axes(a.axis or DEFAULT_AXES, a.mode,
                                    check_names=a.scenario not in ARM_SCENARIOS)
    except studies.StudyError as exc:
        return [(True, f"argument --axis: {exc}")]
    return [(a.mc_runs == 0 and a.spread != 1.0,
             "argument --spread: needs --mc-runs >= 1 (the grid runs the nominal scenario "
             "otherwise)")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    is_main = cli.start(args)
    t0 = time.perf_counter()
    with cli.errors(args):
        base = cli.scenario(args)
        args.axes = cli.named("--axis", studies.parse_axes, args.axis or DEFAULT_AXES,
                              args.mode, base)  # the names and sizes of this scenario
        model = studies.default_model(args.spread, base=base) if args.mc_runs else None
        try:  # every grid point a valid scenario (NumPy checks, nothing compiled), no axis
            # on a field the model samples
            studies.GainGrid(base, args.axes, args.mode, model, args.mc_runs)
        except jaxvs.ScenarioError as exc:
            raise jaxvs.ScenarioError(f"--axis: {exc}") from exc
        out = cli.prepare_out(args, command="gain_grid")
        grid, res = studies.gain_grid(base, args.axes, mode=args.mode, model=model,
                                      mc_runs=args.mc_runs, **cli.study_options(args))
        cli.require_complete(res)
        # Every process takes part in the step checks (studies over all devices); process 0
        # alone writes.
        progress = not args.no_progress
        failures = studies.check_failures(grid, res, factor=args.check_step, chunk=args.chunk,
                                          progress=progress, executor=cli.executor(args))
        table = studies.grid_table(grid, res, zone_margin=args.zone_margin, failures=failures)
        best = studies.best_point(table, metric=args.metric)
        check = (studies.check_grid(grid, table, best, failures, metric=args.metric,
                                    chunk=args.chunk, progress=progress,
                                    executor=cli.executor(args))
                 if args.check_step else None)
        if is_main:
            info = reports.study_info(res, command=cli.command("gain_grid.py", argv), t0=t0)
            print("\n".join(reports.write_gain_grid(
                out, grid, res, failures, metric=args.metric, zone_margin=args.zone_margin,
                table=table, best=best, check=check, plots=not args.no_plots, info=info)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
