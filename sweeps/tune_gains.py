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
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import fail, integer, nonnegative, number, own_out, positive  # noqa: E402

SEED_MAX = 2**31 - 1


def build_parser():
    p = argparse.ArgumentParser(prog="tune_gains.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    seed = integer(0, SEED_MAX)
    p.add_argument("--out", default="results/tune_gains",
                   help="output folder of its own (new, empty or an earlier run's), created "
                        "if needed; must be writable; locked while the command runs "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=seed, default=0,
                   help="seed of the training plants (default: %(default)s)")
    p.add_argument("--heldout-seed", type=seed, default=None,
                   help="seed of the held-out plants, not --seed (default: --seed + 1000)")
    p.add_argument("--iters", type=integer(1), default=40,
                   help="gradient steps (default: %(default)s)")
    p.add_argument("--horizon", type=positive, default=6.0,
                   help="simulated seconds per run, a whole number of 1 ms steps (default: "
                        "%(default)g; 6 s includes the r-zone entry at ~4.4 s and the exit at "
                        "~5.4 s)")
    p.add_argument("--batch", type=integer(1), default=8,
                   help="training plants per gradient step (default: %(default)s)")
    p.add_argument("--heldout", type=integer(1), default=32,
                   help="held-out plants (default: %(default)s)")
    p.add_argument("--spread", type=number(0, hi=99.0), default=20.0,
                   help="plant uncertainty, percent, 0 to 99 (uniform on m1, m2, lc1, lc2, I1, "
                        "I2) (default: %(default)g)")
    p.add_argument("--tune", default="Lambda,K,Kk",
                   help="comma-separated gains to tune (Lambda, K, Gamma, L, Mm, Bb, Kk) "
                        "(default: %(default)s)")
    p.add_argument("--shared", action="store_true",
                   help="one scalar per gain instead of one per diagonal entry")
    p.add_argument("--transform", default="log", choices=("log", "softplus"),
                   help="parametrisation of the tuned gains (default: %(default)s)")
    p.add_argument("--lr", type=positive, default=0.1,
                   help="peak learning rate, log-gain units (default: %(default)g)")
    p.add_argument("--schedule", default="cosine", choices=("cosine", "warmup_cosine", "constant"),
                   help="learning-rate schedule (default: %(default)s)")
    p.add_argument("--clip", type=positive, default=1.0,
                   help="global gradient-norm clip (default: %(default)g)")
    p.add_argument("--mode", default="auto", choices=("auto", "reverse", "forward"),
                   help="reverse (checkpointed) or forward-mode gradients; auto: forward while "
                        "batch x tuned scalars <= 192 (default: %(default)s)")
    p.add_argument("--checkpoint-every", type=integer(0), default=250,
                   help="remat chunk (steps) for reverse mode; 0 = none (default: %(default)s)")
    p.add_argument("--w-ise", type=nonnegative, default=1e-3,
                   help="weight of ISE, 1/(px^2 s) (default: %(default)g)")
    p.add_argument("--w-effort", type=nonnegative, default=1e-3,
                   help="weight of effort, 1/(N^2 m^2 s) (default: %(default)g)")
    p.add_argument("--w-zone", type=nonnegative, default=1e5,
                   help="weight of r-zone penalty, 1/(m^2 s) (default: %(default)g)")
    p.add_argument("--grid-span", type=number(1, strict=True), default=4.0,
                   help="grid cells cover [v/span, v*span] around each paper gain, span > 1 "
                        "(default: %(default)g)")
    p.add_argument("--grid-per-entry", action="store_true",
                   help="grid over every tuned scalar instead of one factor per gain")
    p.add_argument("--no-grid", action="store_true", help="skip the grid-sweep baseline")
    p.add_argument("--plot-duration", type=positive, default=20.0,
                   help="seconds of the nominal before/after simulation, a whole number of "
                        "1 ms steps (default: %(default)g)")
    p.add_argument("--docs", default=None, help="also save the plots here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_args(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.heldout_seed is None:
        args.heldout_seed = args.seed + 1000
        if args.heldout_seed > SEED_MAX:
            p.error(f"argument --heldout-seed: --seed + 1000 is above {SEED_MAX}; give "
                    f"--heldout-seed")
    if args.heldout_seed == args.seed:
        p.error("argument --heldout-seed: must differ from --seed (held-out plants)")
    return args


def prepare(args):
    """Everything the options decide, checked before anything is simulated: the folders,
    the objective, the tuned gains, the plant batches and the nominal run. Raises a
    ``JaxvsError`` naming the option."""
    from jaxvs._io import check_out_dir
    from jaxvs.errors import JaxvsError, TuningError
    from jaxvs.sim.scenario import paper_scenario
    from jaxvs.tuning import Objective, parametrize, plant_batch
    from jaxvs.tuning.objective import tuning_batch

    args.out = own_out(args)
    if args.docs is not None:  # a folder of figures beside others (the README's docs/)
        args.docs = check_out_dir(args.docs, "--docs", own=False)
    base = paper_scenario()
    for opt, v in (("--horizon", args.horizon), ("--plot-duration", args.plot_duration)):
        try:
            paper_scenario(duration=float(v))
        except JaxvsError as exc:
            raise TuningError(f"{opt} {v:g}: {exc}") from exc
    objective = Objective(w_ise=args.w_ise, w_effort=args.w_effort, w_zone=args.w_zone,
                          horizon=args.horizon, checkpoint_every=args.checkpoint_every).check()
    try:
        parametrization = parametrize(args.tune, base, transform=args.transform,
                                      shared=args.shared)
    except JaxvsError as exc:
        raise TuningError(f"--tune {args.tune!r}: {exc}") from exc
    train = plant_batch(base, args.seed, args.batch, args.spread)
    held = plant_batch(base, args.heldout_seed, args.heldout, args.spread)
    for opt, batch in (("--spread", train), ("--spread", held)):
        try:
            tuning_batch(batch, objective.horizon)
        except JaxvsError as exc:
            raise TuningError(f"{opt} {args.spread:g}: {exc}") from exc
    return base, objective, parametrization, train, held


def _na(v, spec):
    """``format(v, spec)``, or ``n/a`` (right-aligned) for a missing value (NaN: ``max_err``
    when the horizon is not longer than the transient)."""
    v = float(v)
    return format(v, spec) if np.isfinite(v) else format("n/a", f">{spec.split('.')[0]}")


def _gains_json(gains):
    from jaxvs.studies.axes import GAIN_SHAPES

    return {k: np.asarray(getattr(gains, k), np.float64).tolist() for k in GAIN_SHAPES}


def _plot_loss(hist, grid, path_list, savefig):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    it = np.arange(len(hist["loss"]))
    ax.plot(it, hist["loss"], "o-", ms=3, label="gradient (Adam), training batch")
    if grid is not None:
        ax.axhline(grid["objective"], color="C1", ls="--",
                   label=f"best of {grid['n_points']}-point grid, training batch")
    masked = np.asarray(hist["n_masked"])
    if masked.any():
        ax.plot(it[masked > 0], np.asarray(hist["loss"])[masked > 0], "rx", label="masked runs")
    ax.set_xlabel("iteration (one batch of closed-loop runs each)")
    ax.set_ylabel("objective J")
    ax.set_title("Gain tuning: objective per iteration")
    ax.grid(alpha=0.3)
    ax.legend()
    for p in path_list:
        savefig(fig, p, dpi=120)
    plt.close(fig)


def _plot_before_after(runs, path_list, savefig):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7.0, 7.0), sharex=True, constrained_layout=True)
    taus = ([], [])
    for (label, r), color in zip(runs.items(), ("C0", "C3", "C2")):
        t = np.asarray(r.t)
        axes[0].semilogy(t, np.linalg.norm(np.asarray(r.xi_err), axis=-1) + 1e-3, color=color,
                         label=label)
        tau = np.asarray(r.tau)
        for j in range(2):
            peak = np.nanmax(np.abs(tau[:, j]))
            axes[1 + j].plot(t, tau[:, j], color=color, label=f"{label} (max |tau| {peak:.0f})")
            taus[j].append(tau[:, j])
    axes[0].set_ylabel("|image error| (px)")
    axes[1].set_ylabel("tau1 (N m)")
    axes[2].set_ylabel("tau2 (N m)")
    axes[2].set_xlabel("t (s)")
    axes[0].set_title("Nominal scenario before and after tuning")
    for j in range(2):  # robust limits: brief peaks at the r-zone entry/exit are clipped
        a = np.concatenate(taus[j])
        lo, hi = np.nanpercentile(a, [0.5, 99.5])
        pad = 0.5 * (hi - lo)
        axes[1 + j].set_ylim(lo - pad, hi + pad)
        axes[1 + j].legend(fontsize=7, loc="upper right")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    for p in path_list:
        savefig(fig, p, dpi=120)
    plt.close(fig)


def main(argv=None):
    """Run the tuning; bad input is a one-line error (exit 2) before anything is simulated,
    a file error while writing exit 1."""
    args = parse_args(argv)
    t_start = time.perf_counter()
    try:
        prepared = prepare(args)
    except ValueError as exc:  # every jaxvs input error is a ValueError
        fail(str(exc))
    try:
        return _run(args, *prepared, t_start=t_start, argv=argv)
    except ValueError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"{exc}", code=1)


def _run(args, base, objective, parametrization, train, held, *, t_start, argv):
    import matplotlib

    matplotlib.use("Agg")
    import jax
    from tqdm.auto import tqdm

    from jaxvs import simulate
    from jaxvs._io import run_info, savefig, write_json, write_text
    from jaxvs.sim.rollout import METRIC_NAMES
    from jaxvs.tuning import evaluate, grid_search, tune

    print(f"tuning {parametrization.size} scalars ({args.tune}{', shared' if args.shared else ''}) on "
          f"{args.batch} plants (±{args.spread:g} %, seed {args.seed}), horizon "
          f"{args.horizon:g} s, {args.iters} iterations, mode {args.mode}", flush=True)

    lines = ["iter,loss,n_masked,grad_norm,lr"]

    def log(i, val, info):
        tqdm.write(f"iter {i:3d}  J = {val:.5f}  masked = {int(info['n_masked'])}")

    res = tune(train, parametrization=parametrization, objective=objective, iters=args.iters, lr=args.lr,
               schedule=args.schedule, clip=args.clip, mode=args.mode,
               progress=not args.no_progress, callback=log)
    h = res.history
    for i in range(len(h["loss"])):
        lines.append(f"{i},{h['loss'][i]:.8g},{h['n_masked'][i]},{h['grad_norm'][i]:.6g},"
                     f"{h['lr'][i]:.6g}")
    write_text(args.out / "loss_history.csv", "\n".join(lines) + "\n")

    grid = None
    if not args.no_grid:
        print(f"grid sweep: at most {args.iters} points x {args.batch} plants (at most the "
              f"{res.n_simulations} closed-loop simulations of the gradient run)", flush=True)
        grid = grid_search(parametrization, train, objective, budget=args.iters,
                           span=args.grid_span, tied=not args.grid_per_entry,
                           progress=not args.no_progress)
        kind = "per entry" if not grid["tied"] else "one factor per gain"
        print(f"grid counts {grid['counts']} ({kind}): {grid['n_points']} points, "
              f"{grid['n_simulations']} simulations; best training J = {grid['objective']:.4f}",
              flush=True)

    t_eval = time.perf_counter()
    candidates = {"paper": parametrization.init, "tuned": res.params}
    if grid is not None:
        candidates["grid_best"] = grid["params"]
    heldout = {k: evaluate(p, held, objective, parametrization)
               for k, p in candidates.items()}
    training = {k: evaluate(p, train, objective, parametrization)
                for k, p in candidates.items()}
    eval_s = time.perf_counter() - t_eval

    print(f"\nheld-out plants (seed {args.heldout_seed}, n = {args.heldout}), horizon "
          f"{args.horizon:g} s:")
    print(f"{'gains':>10} {'objective':>10} {'ise px2s':>10} {'effort':>10} "
          f"{'zone m2s':>10} {'max_err':>8} {'min_clr':>8} {'diverged':>8}")
    for k, e in heldout.items():
        m = e["metrics"]
        print(f"{k:>10} {e['objective']:10.4f} {m['ise']:10.2f} {m['effort']:10.1f} "
              f"{m['zone_penalty']:10.3g} {_na(m['max_err'], '8.3f')} "
              f"{_na(m['min_clearance'], '8.4f')} "
              f"{e['n_diverged']:8d}")

    # Nominal scenario (paper plant) over --plot-duration, before and after.
    gains = {k: parametrization.apply(p, base.gains) for k, p in candidates.items()}
    nominal = base.replace(duration=float(args.plot_duration))
    save_every = max(1, int(round(0.01 / base.dt)))
    labels = {"paper": "paper gains", "tuned": "gradient-tuned", "grid_best": "grid best"}
    runs = {labels[k]: simulate(nominal.replace(gains=g), save_every=save_every)
            for k, g in gains.items()}
    nominal_metrics = {k: {f: float(getattr(r.metrics, f)) for f in METRIC_NAMES
                           if f not in ("status", "t_fail")} | {"status": int(r.metrics.status)}
                       for k, r in zip(gains, runs.values())}

    outs = [args.out] + ([args.docs] if args.docs else [])
    _plot_loss(h, grid, [d / "tuning_loss.png" for d in outs], savefig)
    _plot_before_after(runs, [d / "tuning_before_after.png" for d in outs], savefig)

    tuned_json = {"tuned": _gains_json(gains["tuned"]), "paper": _gains_json(gains["paper"]),
                  "tuned_diagonals": res.gains}
    if grid is not None:
        tuned_json["grid_best"] = _gains_json(gains["grid_best"])
    write_json(args.out / "tuned_gains.json", tuned_json)

    summary = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "objective": {"w_ise": objective.w_ise, "w_effort": objective.w_effort,
                      "w_zone": objective.w_zone, "horizon_s": objective.horizon,
                      "diverged_loss": objective.diverged_loss},
        "tuned_scalars": parametrization.size,
        "heldout": {"seed": args.heldout_seed, "n": args.heldout,
                    "objective_before": heldout["paper"]["objective"],
                    "objective_after": heldout["tuned"]["objective"],
                    "objective_grid_best": (heldout["grid_best"]["objective"]
                                            if grid is not None else None),
                    "details": heldout},
        "training": {"seed": args.seed, "n": args.batch,
                     "objective_before": training["paper"]["objective"],
                     "objective_after": training["tuned"]["objective"],
                     "objective_grid_best": (training["grid_best"]["objective"]
                                             if grid is not None else None)},
        "gradient": {"mode": res.mode, "n_simulations": res.n_simulations,
                     "best_iter": res.best_iter,
                     "loss": h["loss"], "n_masked": h["n_masked"],
                     "compile_s": res.compile_s, "run_s": res.run_s},
        "grid": (None if grid is None else
                 {k: grid[k] for k in ("counts", "tied", "n_points", "n_simulations",
                                       "objective", "run_s")} | {"span": args.grid_span}),
        "gains": {"paper": parametrization.gains_dict(parametrization.init), "tuned": res.gains,
                  "grid_best": None if grid is None else grid["gains"]},
        "nominal": {"duration_s": args.plot_duration, **nominal_metrics},
        "run_info": run_info() | {"eval_s": eval_s,
                                  "total_s": time.perf_counter() - t_start,
                                  "argv": sys.argv[1:] if argv is None else list(argv)},
    }
    write_json(args.out / "summary.json", summary)
    before, after = heldout["paper"]["objective"], heldout["tuned"]["objective"]
    msg = (f"\nheld-out objective: paper {before:.4f} -> tuned {after:.4f} "
           f"({100 * (after - before) / before:+.1f} %)")
    if grid is not None:
        msg += f"; grid best {heldout['grid_best']['objective']:.4f}"
    print(msg)
    print(f"tuned gains: {res.gains}")
    print(f"wrote {args.out}/summary.json, tuned_gains.json and plots "
          f"({time.perf_counter() - t_start:.0f} s; jax {jax.__version__})")
    return summary


if __name__ == "__main__":
    main()
