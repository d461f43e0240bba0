#!/usr/bin/env python
"""Monte Carlo robustness study of a scenario preset (jaxvs.studies.monte_carlo).

Samples the true plant, payload, initial estimate, initial joints, object path, obstacle
position and camera (see --help for the model), streams the runs in chunks over all devices,
re-runs the failed runs at dt/F and classes every failure (controller_divergence,
step_limited, started_in_zone, unreachable, not_checked; jaxvs.studies.failures), and writes
into --out: summary.json (headline figures, failure classes; host/device facts and timings
under "run_info"), runs.csv (every run: sampled values, metrics, failure reason, start
clearance and failure class), percentiles.csv, results.nc (the runs as a labelled
xarray dataset, netCDF: written when xarray is installed, pip install -e '.[xarray]'),
trajectories.npz (decimated trajectories of the nominal, the worst and --traj-runs runs),
monte_carlo_ecdf.png, monte_carlo_hist.png, monte_carlo_worst.png, study_config.json and
chunks/ (resume data).

    python sweeps/monte_carlo.py --out results/mc                 # 1000 runs x 20 s
    python sweeps/monte_carlo.py --out results/mc --resume        # after Ctrl-C
    python sweeps/monte_carlo.py --out results/mc100k --runs 100000 --chunk 4096
    python sweeps/monte_carlo.py --out results/mc_euler --scenario realistic \\
        --control-update euler
    python sweeps/monte_carlo.py --out results/mc3 --scenario three_link --runs 256
"""

import sys
import time

from jaxvs import studies
from jaxvs.cli import args as cli
from jaxvs.studies import reports


def build_parser():
    p = cli.parser("monte_carlo.py", __doc__, out="results/monte_carlo", chunk=250,
                   scenarios=("paper", "realistic", "contour", "wall", "pattern", "three_link"),
                   options=(*cli.STUDY, "control-update"),
                   epilog="Uncertainty model: " + studies.default_model_text() + "\n\nOn a "
                          "planar arm (--scenario three_link): " + studies.default_model_text(
                              arm=True))
    p.add_argument("--runs", type=cli.runs(), default=1000,
                   help="number of runs (default: %(default)s)")
    p.add_argument("--spread", type=cli.nonnegative, default=1.0,
                   help="scale every spread of the uncertainty model (default: %(default)g)")
    p.add_argument("--worst", type=cli.integer(0), default=5,
                   help="replay and plot the K worst runs: controller divergences first, then "
                        "completed runs by ISE; step-limited and other failures are left out "
                        "(default: %(default)s)")
    p.add_argument("--traj-runs", type=cli.integers, default="",
                   help="comma-separated run indices whose decimated trajectories to save")
    p.add_argument("--save-every", type=cli.integer(1), default=20,
                   help="trajectory decimation in steps, at most the number of steps "
                        "(default: %(default)s, i.e. 50 Hz)")
    return p


def checks(a):
    bad = [i for i in a.traj_runs if not 0 <= i < a.runs]
    return [(bool(bad), f"argument --traj-runs: run indices must lie in [0, {a.runs}) "
                        f"(--runs), got {bad}"),
            (a.save_every * a.dt > a.duration * (1 + 1e-9),
             f"argument --save-every: at most the number of steps (--duration / --dt = "
             f"{a.duration / a.dt:.0f}), got {a.save_every}")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    is_main = cli.start(args)
    with cli.errors(args):
        base = cli.scenario(args)
        model = studies.default_model(args.spread, base=base)
        out = cli.prepare_out(args, command="monte_carlo")
        t0 = time.perf_counter()
        mc, res = studies.monte_carlo(base, model, args.runs, **cli.study_options(args))
        cli.require_complete(res)
        # Every process takes part in the step check (a study over all devices) and makes
        # the replay; process 0 alone writes.
        failures = studies.check_failures(mc, res, factor=args.check_step, chunk=args.chunk,
                                          progress=not args.no_progress and is_main,
                                          executor=cli.executor(args))
        worst = studies.worst_runs(res.metrics, args.worst, classes=failures.classes)
        t1 = time.perf_counter()
        nominal, trajs = studies.replay(
            mc, sorted(set(worst.tolist()) | set(args.traj_runs)), save_every=args.save_every,
            noise_seed=args.seed + 1)
        t_replay = time.perf_counter() - t1
        if is_main:
            info = reports.study_info(res, command=cli.command("monte_carlo.py", argv), t0=t0,
                                      replay_s=t_replay)
            print("\n".join(reports.write_monte_carlo(
                out, mc, res, failures, zone_margin=args.zone_margin, worst=worst,
                traj_runs=args.traj_runs, nominal=nominal, trajs=trajs,
                plots=not args.no_plots, info=info,
                model_text=studies.default_model_text(base))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
