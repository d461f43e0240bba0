"""Tune the controller gains by gradient descent through the closed loop.

Starts from the paper's gains (docs/model.md §6–§7), minimises the objective of :mod:`jaxvs.tuning`
(weighted ISE + effort + r-zone penalty) over a batch of Monte Carlo plants (masses, centres
of gravity and inertias ±``--spread`` %) with Adam, and then

* evaluates the paper, tuned and grid-best gains on held-out plants drawn with another seed;
* compares against the best point of a log-spaced grid over the same tuned scalars, given the
  same number of closed-loop simulations (``iters × batch``);
* simulates the nominal scenario before and after tuning (image error and torques).

Writes to ``--out`` (default ``results/tune_gains``): ``tuned_gains.json``, ``summary.json``
(held-out objective before and after, the gains, timings and host facts under ``run_info``),
``loss_history.csv``, ``tuning_loss.png`` and ``tuning_before_after.png`` (also copied to
``--docs`` if given). Every option, the folders and the tuning problem are checked before
anything is simulated (docs/bad_inputs.md; exit 2).

Example::

    python sweeps/tune_gains.py --out results/tune --seed 0 --iters 40
    python sweeps/tune_gains.py --out results/tune3 --scenario three_link --iters 10

On a planar arm (--scenario three_link, docs/model.md §14) the plants vary every link's mass,
centre of mass and inertia, and the tuned diagonals have the arm's sizes (K 3, Gamma and L 9).
"""

import sys
import time

from jaxvs import tuning
from jaxvs.cli import args as cli
from jaxvs.tuning import report

SEED_MAX = 2**31 - 1


def build_parser():
    seed = cli.integer(0, SEED_MAX)
    p = cli.parser("tune_gains.py", __doc__, out="results/tune_gains", epilog="",
                   scenarios=("paper", "contour", "wall", "three_link"), options=())
    p.add_argument("--seed", type=seed, default=0,
                   help="seed of the training plants (default: %(default)s)")
    p.add_argument("--heldout-seed", type=seed, default=None,
                   help="seed of the held-out plants, not --seed (default: --seed + 1000)")
    p.add_argument("--iters", type=cli.integer(1), default=40,
                   help="gradient steps (default: %(default)s)")
    p.add_argument("--horizon", type=cli.positive, default=6.0,
                   help="simulated seconds per run, a whole number of 1 ms steps (default: "
                        "%(default)g; 6 s includes the r-zone entry at ~4.9 s and the exit at "
                        "~5.7 s)")
    cli.plant_options(p, batch=8, heldout=32)
    p.add_argument("--tune", default="Lambda,K,Kk",
                   help="comma-separated gains to tune (Lambda, K, Gamma, L, Mm, Bb, Kk, b0, "
                        "b1, or a leaf of the control law by its dotted name, e.g. "
                        "controller.K) (default: %(default)s)")
    p.add_argument("--shared", action="store_true",
                   help="one scalar per gain instead of one per diagonal entry")
    p.add_argument("--transform", default="log", choices=tuning.TRANSFORMS,
                   help="parametrisation of the tuned gains (default: %(default)s)")
    cli.optimizer_options(p, "log-gain units")
    cli.objective_options(p, remat="steps")
    p.add_argument("--grid-span", type=cli.number(1, strict=True), default=4.0,
                   help="grid cells cover [v/span, v*span] around each paper gain, span > 1 "
                        "(default: %(default)g)")
    p.add_argument("--grid-per-entry", action="store_true",
                   help="grid over every tuned scalar instead of one factor per gain")
    p.add_argument("--no-grid", action="store_true", help="skip the grid-sweep baseline")
    p.add_argument("--plot-duration", type=cli.positive, default=20.0,
                   help="seconds of the nominal before/after simulation, a whole number of "
                        "1 ms steps (default: %(default)g)")
    p.add_argument("--docs", default=None, help="also save the plots here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv=None):
    """Bad input is a one-line error (exit 2) before anything is simulated, a file error
    while writing exit 1."""
    args = cli.parse(build_parser(), argv, lambda a: cli.heldout_seed(a, SEED_MAX))
    t_start = time.perf_counter()
    cli.start(args)
    with cli.errors(args):
        out = cli.prepare_out(args, command="tune_gains")
        docs = (None if args.docs is None  # a folder of figures beside other files
                else cli.prepare_out(args, "--docs", own=False))
        base = cli.scenario(args)
        for opt, v in (("--horizon", args.horizon), ("--plot-duration", args.plot_duration)):
            cli.named(f"{opt} {v:g}", cli.make_scenario, args.scenario, duration=float(v))
        objective = tuning.Objective(w_ise=args.w_ise, w_effort=args.w_effort,
                                     w_zone=args.w_zone, horizon=args.horizon,
                                     checkpoint_every=args.checkpoint_every).check()
        pz = cli.named(f"--tune {args.tune!r}", tuning.parametrize, args.tune, base,
                       transform=args.transform, shared=args.shared)
        train, held = (tuning.plant_batch(base, s, n, args.spread) for s, n in
                       ((args.seed, args.batch), (args.heldout_seed, args.heldout)))
        for b in (train, held):
            cli.named(f"--spread {args.spread:g}", tuning.tuning_batch, b, objective.horizon)

        print(f"tuning {pz.size} scalars ({args.tune}{', shared' if args.shared else ''}) on "
              f"{args.batch} plants (±{args.spread:g} %, seed {args.seed}), horizon "
              f"{args.horizon:g} s, {args.iters} iterations, mode {args.mode}", flush=True)
        res = tuning.tune(train, parametrization=pz, objective=objective, iters=args.iters,
                          lr=args.lr, schedule=args.schedule, clip=args.clip, mode=args.mode,
                          progress=not args.no_progress, callback=report.progress_log())
        grid = None
        if not args.no_grid:
            print(f"grid sweep: at most {args.iters} points x {args.batch} plants (at most the "
                  f"{res.n_simulations} closed-loop simulations of the gradient run)",
                  flush=True)
            grid = tuning.grid_search(pz, train, objective, budget=args.iters,
                                      span=args.grid_span, tied=not args.grid_per_entry,
                                      progress=not args.no_progress)
            print(f"grid counts {grid['counts']} ("
                  f"{'per entry' if not grid['tied'] else 'one factor per gain'}): "
                  f"{grid['n_points']} points, {grid['n_simulations']} simulations; best "
                  f"training J = {grid['objective']:.4f}", flush=True)
        t_eval = time.perf_counter()
        candidates = {"paper": pz.init, "tuned": res.params}
        if grid is not None:
            candidates["grid_best"] = grid["params"]
        heldout = {k: tuning.evaluate(p, held, objective, pz) for k, p in candidates.items()}
        training = {k: tuning.evaluate(p, train, objective, pz) for k, p in candidates.items()}
        eval_s = time.perf_counter() - t_eval
        print("\n".join(report.heldout_lines(heldout, seed=args.heldout_seed, n=args.heldout,
                                             horizon=args.horizon)))
        gains = {k: pz.gain_set(p, base) for k, p in candidates.items()}
        runs, nominal = report.nominal_runs(base, gains, duration=args.plot_duration,
                                            save_every=max(1, int(round(0.01 / base.dt))))
        info = cli.run_info(argv, eval_s=eval_s, total_s=time.perf_counter() - t_start)
        print("\n".join(report.write_tune_gains(
            out, config=vars(args), objective=objective, parametrization=pz, result=res,
            grid=grid, heldout=heldout, training=training, gains=gains, runs=runs,
            nominal_metrics=nominal, plot_duration=args.plot_duration, docs=docs, info=info)))
        print(f"wrote {out}/summary.json, tuned_gains.json and plots "
              f"({time.perf_counter() - t_start:.0f} s; jax {info['jax']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
