"""Tune the controller gains by gradient descent through the closed loop.

Starts from the paper's gains (docs/model.md §6–§7), minimises the objective of :mod:`jaxvs.tuning`
(weighted ISE + effort + r-zone penalty) over a batch of Monte Carlo plants (masses, centres
of gravity and inertias ±``--spread`` %) with Adam, and then

* evaluates the paper, tuned and grid-best gains on held-out plants drawn with another seed;
* compares against the best point of a log-spaced grid over the same tuned scalars, given the
  same number of closed-loop simulations (``iters × batch``);
* simulates the nominal scenario before and after tuning (image error and torques).

Writes to ``--out``: ``tuned_gains.json``, ``summary.json`` (held-out objective before and
after, the gains, timings and host facts under ``run_info``), ``loss_history.csv``,
``tuning_loss.png`` and ``tuning_before_after.png`` (also copied to ``--docs`` if given).

Example::

    python sweeps/tune_gains.py --out runs/tune --seed 0 --iters 40
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/tune_gains"), help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the training plants")
    p.add_argument("--heldout-seed", type=int, default=None,
                   help="seed of the held-out plants (default: seed + 1000)")
    p.add_argument("--iters", type=int, default=40, help="gradient steps")
    p.add_argument("--horizon", type=float, default=6.0,
                   help="simulated seconds per run (6 s includes the r-zone entry at ~4.4 s "
                        "and the exit at ~5.4 s)")
    p.add_argument("--batch", type=int, default=8, help="training plants per gradient step")
    p.add_argument("--heldout", type=int, default=32, help="held-out plants")
    p.add_argument("--spread", type=float, default=20.0,
                   help="plant uncertainty, percent (uniform on m1, m2, lc1, lc2, I1, I2)")
    p.add_argument("--tune", default="Lambda,K,Kk",
                   help="comma-separated gains to tune (Lambda, K, Gamma, L, Mm, Bb, Kk)")
    p.add_argument("--shared", action="store_true",
                   help="one scalar per gain instead of one per diagonal entry")
    p.add_argument("--transform", default="log", choices=("log", "softplus"))
    p.add_argument("--lr", type=float, default=0.1, help="peak learning rate (log-gain units)")
    p.add_argument("--schedule", default="cosine", choices=("cosine", "warmup_cosine", "constant"))
    p.add_argument("--clip", type=float, default=1.0, help="global gradient-norm clip")
    p.add_argument("--mode", default="auto", choices=("auto", "reverse", "forward"),
                   help="reverse (checkpointed) or forward-mode gradients; auto: forward while "
                        "batch x tuned scalars <= 192")
    p.add_argument("--checkpoint-every", type=int, default=250,
                   help="remat chunk (steps) for reverse mode; 0 = none")
    p.add_argument("--w-ise", type=float, default=1e-3, help="weight of ISE, 1/(px^2 s)")
    p.add_argument("--w-effort", type=float, default=1e-3, help="weight of effort, 1/(N^2 m^2 s)")
    p.add_argument("--w-zone", type=float, default=1e5, help="weight of r-zone penalty, 1/(m^2 s)")
    p.add_argument("--grid-span", type=float, default=4.0,
                   help="grid cells cover [v/span, v*span] around each paper gain")
    p.add_argument("--grid-per-entry", action="store_true",
                   help="grid over every tuned scalar instead of one factor per gain")
    p.add_argument("--no-grid", action="store_true", help="skip the grid-sweep baseline")
    p.add_argument("--plot-duration", type=float, default=20.0,
                   help="seconds of the nominal before/after simulation")
    p.add_argument("--docs", type=Path, default=None, help="also save the plots here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    for name in ("iters", "batch", "heldout"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    for name in ("horizon", "lr", "clip", "plot_duration"):
        if not getattr(args, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.heldout_seed is None:
        args.heldout_seed = args.seed + 1000
    if args.heldout_seed == args.seed:
        p.error("--heldout-seed must differ from --seed (held-out plants)")
    return args


def _gains_json(gains):
    from jaxvs.gains import GAIN_SHAPES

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
    args = parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import jax
    from tqdm.auto import tqdm

    from jaxvs import simulate
    from jaxvs._io import run_info, savefig, write_json, write_text
    from jaxvs.rollout import METRIC_NAMES
    from jaxvs.scenario import paper_scenario
    from jaxvs.tuning import (Objective, evaluate, grid_search, parametrize, plant_batch,
                              tune)

    t_start = time.perf_counter()
    base = paper_scenario()
    objective = Objective(w_ise=args.w_ise, w_effort=args.w_effort, w_zone=args.w_zone,
                          horizon=args.horizon, checkpoint_every=args.checkpoint_every).check()
    parametrization = parametrize(args.tune, base, transform=args.transform, shared=args.shared)
    train = plant_batch(base, args.seed, args.batch, args.spread)
    held = plant_batch(base, args.heldout_seed, args.heldout, args.spread)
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
              f"{m['zone_penalty']:10.3g} {m['max_err']:8.3f} {m['min_clearance']:8.4f} "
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
