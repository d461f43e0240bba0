#!/usr/bin/env python
"""Monte Carlo robustness study of the paper scenario (jaxvs.studies.monte_carlo).

Samples the true plant, payload, initial estimate, initial joints, object path, obstacle
position and camera (see --help for the model), streams the runs in chunks over all devices,
re-runs the failed runs at dt/F and classes every failure (controller_divergence,
step_limited, started_in_zone, unreachable, not_checked; jaxvs.studies.failures), and writes
into --out: summary.json (headline figures, failure classes; host/device facts and timings
under "run_info"), runs.csv (every run: sampled values, metrics, failure reason, start
clearance and failure class), percentiles.csv,
trajectories.npz (decimated trajectories of the nominal, the worst and --traj-runs runs),
monte_carlo_ecdf.png, monte_carlo_hist.png, monte_carlo_worst.png, study_config.json and
chunks/ (resume data).

    python sweeps/monte_carlo.py --out results/mc                 # 1000 runs x 20 s
    python sweeps/monte_carlo.py --out results/mc --resume        # after Ctrl-C
    python sweeps/monte_carlo.py --out results/mc100k --runs 100000 --chunk 4096
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (add_common_args, check_args, integer, nonnegative, plural,  # noqa: E402
                     prepare_out, require_complete, scenario, script_errors, start,
                     study_options)


def model_text():
    """The default uncertainty model as the help text and summary.json state it."""
    from jaxvs.studies import default_model

    return " ".join(default_model.__doc__.split("\n\n")[1].split())


def build_parser():
    p = argparse.ArgumentParser(prog="monte_carlo.py", description=__doc__.split("\n\n")[0],
                                epilog="Uncertainty model: " + model_text(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, default_out="results/monte_carlo", default_chunk=250)
    p.add_argument("--runs", type=integer(1), default=1000,
                   help="number of runs (default: %(default)s)")
    p.add_argument("--spread", type=nonnegative, default=1.0,
                   help="scale every spread of the uncertainty model (default: %(default)g)")
    p.add_argument("--worst", type=integer(0), default=5,
                   help="replay and plot the K worst runs: controller divergences first, then "
                        "completed runs by ISE; step-limited and other failures are left out "
                        "(default: %(default)s)")
    p.add_argument("--traj-runs", default="",
                   help="comma-separated run indices whose decimated trajectories to save")
    p.add_argument("--save-every", type=integer(1), default=20,
                   help="trajectory decimation in steps, at most the number of steps "
                        "(default: %(default)s, i.e. 50 Hz)")
    return p


def parse(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    try:
        args.traj_runs = [int(x) for x in args.traj_runs.split(",") if x.strip()]
    except ValueError:
        p.error(f"argument --traj-runs: must be comma-separated integers, got "
                f"{args.traj_runs!r}")
    bad = [i for i in args.traj_runs if not 0 <= i < args.runs]
    check_args(p, args, [
        (bool(bad), f"argument --traj-runs: run indices must lie in [0, {args.runs}) "
                    f"(--runs), got {bad}"),
        (args.save_every * args.dt > args.duration * (1 + 1e-9),
         f"argument --save-every: at most the number of steps (--duration / --dt = "
         f"{args.duration / args.dt:.0f}), got {args.save_every}")])
    return args


def main(argv=None):
    args = parse(argv)
    is_main = start(args)

    from jaxvs import studies

    with script_errors(args):
        base = scenario(args)
        model = studies.default_model(args.spread)
        out = prepare_out(args)
        t0 = time.perf_counter()
        mc, res = studies.monte_carlo(base, model, args.runs, **study_options(args))
        require_complete(res)
        # Every process takes part in the step check (a study over all devices) and makes
        # the replay; process 0 alone writes.
        m = res.metrics
        failures = studies.check_failures(mc, res, factor=args.check_step, chunk=args.chunk,
                                          progress=not args.no_progress and is_main)
        summary = studies.summarize(m, zone_margin=args.zone_margin, failures=failures)
        t1 = time.perf_counter()
        worst = studies.worst_runs(m, args.worst, classes=failures.classes)
        replay = sorted(set(worst.tolist()) | set(args.traj_runs))
        # One replay batch: the nominal run first, then the chosen runs (keyed: the same runs).
        both = studies.simulate_runs(
            lambda idx: studies.concat_batches(studies.constant_build(base)([0]),
                                               mc.build(idx[1:])),
            [0, *replay], save_every=args.save_every, noise_seed=args.seed + 1)
        t_replay = time.perf_counter() - t1
        if not is_main:
            return 0
        _write(args, out, base, model, mc, res, failures, summary, worst, replay, both,
               t0, t_replay)
    return 0


def _write(args, out, base, model, mc, res, failures, summary, worst, replay, both, t0,
           t_replay):
    import jax

    import jaxvs
    from jaxvs import studies
    from jaxvs.plots import studies as study_plots
    from jaxvs._io import run_info, savefig, write_json, write_npz, write_text

    m = res.metrics
    nominal = jax.tree_util.tree_map(lambda a: a[:1], both)
    trajs = jax.tree_util.tree_map(lambda a: a[1:], both) if replay else None
    nominal_metrics = studies.run_record(
        {k: np.asarray(getattr(nominal.metrics, k)) for k in studies.METRIC_NAMES}, 0)
    check = None
    if failures.factor and failures.checked.size:
        ok = int((np.asarray(failures.fine["status"]) == 0).sum())
        n_failed = int(failures.checked.size)
        check = {"factor": args.check_step, "dt_fine": args.dt / args.check_step,
                 "diverged_runs": n_failed, "ok_at_fine_step": ok,
                 "frac_diverged_at_fine_step": (n_failed - ok) / args.runs}
        print(f"step check: of the {plural(n_failed, 'run')} that failed at dt = {args.dt:g} s, "
              f"{ok} {'completes' if ok == 1 else 'complete'} without failure at "
              f"dt/{args.check_step}")

    table = studies.runs_table(res, sorted(model.dists), mc.build, failures=failures)
    write_text(out / "runs.csv", studies.table_csv(table))
    write_text(out / "percentiles.csv", studies.table_csv(studies.percentiles_table(summary)))
    if trajs is not None:
        write_npz(out / "trajectories.npz", runs=np.asarray(replay),
                  **{f"nominal_{k}": getattr(nominal, k)[0] for k in studies.TRAJECTORY_FIELDS},
                  **{k: getattr(trajs, k) for k in studies.TRAJECTORY_FIELDS})
    files = ["summary.json", "runs.csv", "percentiles.csv", "study_config.json"]
    if trajs is not None:
        files.append("trajectories.npz")
    plot_nominal = {k: np.nan if v is None else v for k, v in nominal_metrics.items()}
    if not args.no_plots:
        savefig(study_plots.metric_ecdfs(m, plot_nominal, zone_margin=args.zone_margin),
                out / "monte_carlo_ecdf.png", dpi=110)
        savefig(study_plots.metric_histograms(m, plot_nominal), out / "monte_carlo_hist.png",
                dpi=110)
        files += ["monte_carlo_ecdf.png", "monte_carlo_hist.png"]
        if len(worst):
            sel = [replay.index(i) for i in worst]
            sub = jax.tree_util.tree_map(lambda a: a[np.asarray(sel)], trajs)
            labels = [f"run {i}: ISE {m['ise'][i]:.3g}" + (
                "" if m["status"][i] == 0 else
                f", {jaxvs.describe_status(m['status'][i])} at {m['t_fail'][i]:.3g} s "
                f"({failures.classes[i]})") for i in worst]
            fig = study_plots.worst_runs_figure(
                nominal, sub, labels,
                obstacle=(np.asarray(base.obstacle.center), float(base.obstacle.r)))
            savefig(fig, out / "monte_carlo_worst.png", dpi=110)
            files.append("monte_carlo_worst.png")

    info = run_info()
    info["command"] = " ".join(["python", "sweeps/monte_carlo.py", *sys.argv[1:]])
    info["timings"] = {**res.timings, "replay_s": t_replay,
                       "wall_s": time.perf_counter() - t0,
                       "chunks_loaded": res.chunks_loaded, "chunks_run": res.chunks_run}
    info["chunks_set_aside"] = res.set_aside
    headline = _headline(summary, failures.factor)
    write_json(out / "summary.json", {
        "study": "monte_carlo", "config": res.config, "uncertainty_model": model_text(),
        "nominal": nominal_metrics, "headline": headline, **summary, "step_check": check,
        "worst_rule": studies.WORST_RULE,
        "worst_runs": [{"run": int(i), "failure_class": str(failures.classes[i]),
                        **studies.run_record(m, i)} for i in worst],
        "files": files, "run_info": info})
    h = summary["metrics"]
    cls = summary["failure_classes"]
    print(f"{plural(summary['n_runs'], 'run')}: {headline['frac_divergence']:.2%} "
          f"{headline['what']}; failures by class "
          + ", ".join(f"{k} {v}" for k, v in cls.items())
          + f"; {summary['started_in_zone']} started in the zone; "
          f"{summary['frac_zone_entered']:.2%} entered the zone")
    pct = lambda k, p, f: "n/a" if h[k] is None else format(h[k][p], f)  # noqa: E731
    print(f"ISE p50 {pct('ise', 'p50', '.4g')} p95 {pct('ise', 'p95', '.4g')} px² s; max_err "
          f"p95 {pct('max_err', 'p95', '.3g')} px"
          + (" (runs not longer than the transient)"
             if h["max_err"] is None and summary["n_ok"] else "") + f"; wrote {out}")


def _headline(summary, factor):
    """The divergence figure to quote: step-checked when a step check was made."""
    if factor:
        return {"frac_divergence": summary["frac_controller_divergence"],
                "what": f"controller divergence (still fails at dt/{factor})",
                "step_checked": True}
    return {"frac_divergence": summary["frac_diverged"],
            "what": "failed at dt (not step-checked)", "step_checked": False}


if __name__ == "__main__":
    sys.exit(main())
