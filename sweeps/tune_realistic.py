#!/usr/bin/env python
"""The paper's gains on real hardware (jaxvs.realistic_scenario: 1 kHz digital controller,
50 Hz camera with 20 ms latency, 0.5 px noise, quantised 640 x 480 px image, torque limits,
friction) against gains tuned for it by the gradient tuner.

The tuner (jaxvs.tuning, forward-mode gradients through the sampled-data loop) tunes the
velocity filter (b0, b1), Lambda, K and the impedance diagonals (Mm, Bb, Kk) on a batch of
training plants (masses, centres of gravity and inertias ±--spread %), each with a fixed
sample of pixel noise, in stages of growing horizon (--horizons), each stage starting from the
previous one's best gains. The paper's gains lose the object out of view at about 2 s, so
over a horizon past that every run fails, is masked (with the objective's penalty) and gives
no gradient: the first stage stops short of it (1.5 s), the second (6 s) includes the
obstacle encounter (r-zone entry at ~4.4 s) so that the impedance gains see a gradient.

Both gain sets then run the nominal plant and held-out plants (another seed, another noise
sample) over --eval-duration s. With --diagnose (default) the nominal run of the paper's gains
is repeated with one effect of the hardware switched off at a time, and with the filters of
the two gain sets swapped, to tell what makes it fail.

Writes to --out: summary.json (a table per gain set: objective, ISE, max error, failures on
the held-out plants, the nominal run, the gains; the diagnosis; training history; timings and
host facts under run_info), tuned_gains.json ({gain: value}, readable by
sweeps/camera_study.py --gains), loss_history.csv, tune_realistic_before_after.png (image error
and torques over time for the nominal plant) and tune_realistic_loss.png.

    python sweeps/tune_realistic.py --out results/tune_realistic
    python sweeps/tune_realistic.py --out results/tr_long --horizons 1.5,6,12 --iters 30 --batch 8
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (SEED_MAX, integer, nonnegative, number, own_out, positive,  # noqa: E402
                     seed)

DIAGNOSES = ("realistic (reference)", "camera every tick (1 kHz, latency 20 ms)",
             "latency 0 (50 Hz)", "no pixel noise, no quantisation", "no torque limits",
             "no friction", "velocity filter poles at -50 rad/s (b0 2500, b1 100)",
             "the tuned velocity filter (b0, b1) only", "tuned gains with the paper's filter")


def _floats(text, what, p):
    try:
        v = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        p.error(f"argument --{what}: must be comma-separated numbers, got {text!r}")
    if not v or not all(math.isfinite(x) and x > 0 for x in v):
        p.error(f"argument --{what}: must be positive finite numbers, got {text!r}")
    return v


def build_parser():
    p = argparse.ArgumentParser(prog="tune_realistic.py", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/tune_realistic",
                   help="output folder of its own (new, empty or an earlier run's), created "
                        "if needed; must be writable; locked while the command runs "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=seed, default=0,
                   help=f"seed of the training plants, 0 to {SEED_MAX}; their noise uses seed "
                        f"+ 1 (default: 0)")
    p.add_argument("--heldout-seed", type=seed, default=None,
                   help="seed of the held-out plants; their noise uses it + 1 (default: seed + "
                        "1000)")
    p.add_argument("--horizons", default="1.5,6",
                   help="tuning stages: simulated seconds per run in each (default: %(default)s)")
    p.add_argument("--iters", type=integer(1), default=40,
                   help="gradient steps per stage (default: %(default)s)")
    p.add_argument("--batch", type=integer(1), default=4,
                   help="training plants per gradient step (default: %(default)s)")
    p.add_argument("--heldout", type=integer(1), default=16,
                   help="held-out plants (default: 16)")
    p.add_argument("--spread", type=number(0, hi=99.0), default=20.0,
                   help="plant uncertainty, percent, 0 to 99 (uniform on m1, m2, lc1, lc2, I1, "
                        "I2) (default: %(default)s)")
    p.add_argument("--tune", default="b0,b1,Lambda,K,Mm,Bb,Kk",
                   help="gains to tune (default: %(default)s)")
    p.add_argument("--lr", type=positive, default=0.1,
                   help="peak learning rate, log-gain units (default: %(default)s)")
    p.add_argument("--schedule", default="cosine",
                   choices=("cosine", "warmup_cosine", "constant"))
    p.add_argument("--clip", type=positive, default=1.0, help="global gradient-norm clip")
    p.add_argument("--mode", default="auto", choices=("auto", "reverse", "forward"),
                   help="gradient mode; auto: forward while batch x tuned scalars <= 192")
    p.add_argument("--checkpoint-every", type=integer(0), default=250,
                   help="remat chunk (ticks) for reverse mode")
    p.add_argument("--w-ise", type=nonnegative, default=1e-3, help="weight of ISE, 1/(px² s)")
    p.add_argument("--w-effort", type=nonnegative, default=1e-3,
                   help="weight of effort, 1/(N² m² s)")
    p.add_argument("--w-zone", type=nonnegative, default=1e5,
                   help="weight of r-zone penalty, 1/(m² s)")
    p.add_argument("--eval-duration", type=positive, default=20.0,
                   help="seconds of the held-out and nominal runs (default: the paper's 20)")
    p.add_argument("--save-every", type=integer(1), default=10,
                   help="trajectory decimation of the nominal runs, ticks (default: 10)")
    p.add_argument("--slow-filter", default="2500,100", metavar="B0,B1",
                   help="also evaluate the paper's gains with only the velocity filter changed "
                        "to these b0, b1 (default: a double pole at -50 rad/s; 'none': skip)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--no-diagnose", action="store_true",
                   help="skip the runs that switch one hardware effect off at a time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_args(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    args.horizon_list = _floats(args.horizons, "horizons", p)
    args.slow = None
    if args.slow_filter.strip().lower() != "none":
        args.slow = _floats(args.slow_filter, "slow-filter", p)
        if len(args.slow) != 2:
            p.error(f"argument --slow-filter: must be B0,B1 or none, got "
                    f"{args.slow_filter!r}")
    if args.heldout_seed is None:
        args.heldout_seed = args.seed + 1000
        if args.heldout_seed > SEED_MAX:
            p.error(f"argument --heldout-seed: --seed + 1000 is above {SEED_MAX}; give "
                    f"--heldout-seed")
    if args.heldout_seed == args.seed:
        p.error("argument --heldout-seed: must differ from --seed (held-out plants)")
    return args


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _table(objective, metrics, n_nominal=1):
    """The held-out statistics of one gain set from its runs' metrics (run 0: nominal)."""
    from jaxvs import describe_status
    from jaxvs.tuning.objective import batch_loss

    m = {k: np.asarray(getattr(metrics, k), np.float64) for k in
         ("ise", "effort", "zone_penalty", "max_err", "max_tau", "min_clearance", "status",
          "t_fail")}
    held = {k: v[n_nominal:] for k, v in m.items()}
    ok = held["status"] == 0
    J = sum(objective.metric_terms(held["ise"], held["effort"], held["zone_penalty"]).values())
    valid = ok & np.isfinite(J)
    out = {"objective": float(batch_loss(objective, J, valid, xp=np)),
           "n_heldout": int(ok.size), "n_failed": int((~ok).sum()),
           "failure_reasons": {describe_status(int(c)): int(n) for c, n in
                               zip(*np.unique(held["status"][~ok], return_counts=True))},
           "t_fail": [_num(t) for t in held["t_fail"][~ok]]}
    for k in ("ise", "max_err", "max_tau", "min_clearance"):
        v = held[k][ok]
        v = v[np.isfinite(v)]
        out[k] = (None if not v.size else
                  {"median": float(np.median(v)), "mean": float(v.mean()),
                   "p95": float(np.percentile(v, 95)), "max": float(v.max()),
                   "min": float(v.min())})
    nom = {k: v[0] for k, v in m.items()}
    out["nominal"] = {"status": describe_status(int(nom["status"])),
                      "t_fail": _num(nom["t_fail"]), "ise": _num(nom["ise"]),
                      "max_err": _num(nom["max_err"]), "max_tau": _num(nom["max_tau"]),
                      "min_clearance": _num(nom["min_clearance"])}
    return out


def _diagonals(gains, names):
    """``{name: diagonal (list) or value}`` of the named gains."""
    from jaxvs.studies.axes import diagonal

    return {k: np.asarray(diagonal(gains, k)).tolist() for k in names}


def _gains_json(gains):
    from jaxvs.studies.axes import GAIN_SHAPES

    return {k: np.asarray(getattr(gains, k), np.float64).tolist() for k in GAIN_SHAPES}


def _plot_before_after(runs, tau_max, title, path, savefig):
    from jaxvs.plots.studies import _figure

    fig = _figure(figsize=(8.0, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    for (label, r), color in zip(runs.items(), ("C3", "C0", "C2")):
        t = np.asarray(r["t"])
        e = np.linalg.norm(np.asarray(r["xi_err"]), axis=-1)
        axes[0].semilogy(t, e + 1e-2, color=color, label=f"{label}: {r['status']}")
        if r["t_fail"] is not None:
            for ax in axes:
                ax.axvline(r["t_fail"], color=color, ls=":", lw=1.2)
            axes[0].annotate(f"{r['status']} at {r['t_fail']:.2f} s", (r["t_fail"], 300),
                             color=color, fontsize=8, ha="left", va="top", xytext=(4, 0),
                             textcoords="offset points")
        tau = np.asarray(r["tau"])
        for j in range(2):
            peak = np.nanmax(np.abs(tau[:, j])) if np.isfinite(tau[:, j]).any() else np.nan
            axes[1 + j].plot(t, tau[:, j], color=color, lw=0.8,
                             label=f"{label} (max |tau| {peak:.0f} N m)")
    for j in range(2):
        for s in (1, -1):
            axes[1 + j].axhline(s * tau_max[j], color="k", ls="--", lw=0.8)
        axes[1 + j].set_ylabel(f"tau{j + 1} (N m)")
        axes[1 + j].legend(fontsize=7, loc="upper right")
    axes[0].axhline(320, color="0.5", ls="--", lw=0.8)
    axes[0].text(0.0, 330, "image edge (320 px)", fontsize=7, color="0.4", va="bottom")
    axes[0].set_ylabel("|image error| (px)")
    axes[0].legend(fontsize=8, loc="lower right")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(title, fontsize=9)
    savefig(fig, path, dpi=120)


def _plot_loss(stages, path, savefig):
    from jaxvs.plots.studies import _figure

    fig = _figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.subplots()
    start = 0
    for k, st in enumerate(stages):
        loss = np.asarray(st["loss"])
        it = start + np.arange(loss.size)
        ax.semilogy(it, loss, "o-", ms=3, label=f"stage {k + 1}: horizon {st['horizon_s']:g} s")
        masked = np.asarray(st["n_masked"])
        if masked.any():
            ax.semilogy(it[masked > 0], loss[masked > 0], "rx")
        start += loss.size
    ax.set_xlabel("iteration (one gradient step on the training batch)")
    ax.set_ylabel("training objective J")
    ax.set_title("Tuning for the realistic scenario (red x: masked runs)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    savefig(fig, path, dpi=120)


def _diagnosis(base, paper, tuned, noise_seed):
    """Nominal runs of the paper's gains with one hardware effect off at a time, and the two
    gain sets with their filters swapped (metrics; one batch, one compiled program)."""
    from jaxvs.sim.batch import stack
    from jaxvs.studies import simulate_runs

    s, a, pl = base.sensor, base.actuator, base.plant
    inf2 = np.array([np.inf, np.inf])
    ref = base.replace(gains=paper)
    variants = [
        ref,
        ref.replace(sensor=s.replace(frame_rate=1000.0)),
        ref.replace(sensor=s.replace(latency=0.0)),
        ref.replace(sensor=s.replace(pixel_noise=0.0, quantize=0.0)),
        ref.replace(actuator=a.replace(tau_max=inf2)),
        ref.replace(plant=pl.replace(friction_viscous=np.zeros(2),
                                     friction_coulomb=np.zeros(2))),
        ref.replace(gains=paper.replace(b0=np.float64(2500.0), b1=np.float64(100.0))),
        ref.replace(gains=paper.replace(b0=tuned.b0, b1=tuned.b1)),
        ref.replace(gains=tuned.replace(b0=paper.b0, b1=paper.b1)),
    ]
    need = int(np.ceil(float(s.latency) * 1000.0 - 1e-9)) + 1  # frames in flight at 1 kHz
    batch = stack([v.replace(frame_buffer=max(base.frame_buffer, need)) for v in variants])
    # Every variant on the same noise key (run index 0 for all): only the switch differs.
    t0 = time.perf_counter()
    r = simulate_runs(lambda idx: batch, np.zeros(len(variants), np.int64),
                      save_every=base.n_steps // base.substeps, noise_seed=noise_seed)
    from jaxvs import describe_status

    m = {k: np.asarray(getattr(r.metrics, k)) for k in ("status", "t_fail", "ise", "max_err",
                                                       "max_tau")}
    return [{"run": name, "status": describe_status(int(m["status"][i])),
             "t_fail": _num(m["t_fail"][i]), "ise": _num(m["ise"][i]),
             "max_err": _num(m["max_err"][i]), "max_tau": _num(m["max_tau"][i])}
            for i, name in enumerate(DIAGNOSES)], {"run_s": time.perf_counter() - t0}


def main(argv=None):
    args = parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from tqdm.auto import tqdm

    import jaxvs
    from jaxvs._io import run_info, savefig, write_json, write_text
    from jaxvs.sim.batch import concat, take
    from jaxvs.errors import TuningError
    from jaxvs.studies import simulate_runs
    from jaxvs.tuning import Objective, parametrize, plant_batch, tune

    t_start = time.perf_counter()
    # Everything is checked before anything compiles: the stage and evaluation scenarios,
    # the parametrisation (bounds, starting values) and the objectives.
    try:
        args.out = own_out(args)
        base = jaxvs.realistic_scenario(dtype=args.dtype)
        for opt, hs in (("--horizons", args.horizon_list), ("--eval-duration",
                                                            [args.eval_duration])):
            for h in hs:
                try:
                    jaxvs.validate(base.replace(duration=float(h)))
                except jaxvs.ScenarioError as exc:
                    raise jaxvs.ScenarioError(f"{opt} {h:g}: {exc}") from exc
        evalb = base.replace(duration=float(args.eval_duration))
        if args.slow is not None:
            try:
                jaxvs.validate(base.replace(gains=base.gains.replace(b0=args.slow[0],
                                                                     b1=args.slow[1])))
            except jaxvs.ScenarioError as exc:
                raise jaxvs.ScenarioError(f"--slow-filter {args.slow_filter}: {exc}") from exc
        try:
            parametrization = parametrize(args.tune, base, dtype=np.float64 if args.dtype ==
                                          "float64" else np.float32)
        except jaxvs.JaxvsError as exc:
            raise TuningError(f"--tune {args.tune!r}: {exc}") from exc
        objectives = [Objective(w_ise=args.w_ise, w_effort=args.w_effort, w_zone=args.w_zone,
                                horizon=float(h), checkpoint_every=args.checkpoint_every,
                                noise_seed=args.seed + 1).check() for h in args.horizon_list]
        train = plant_batch(base, args.seed, args.batch, args.spread)
        held = plant_batch(evalb, args.heldout_seed, args.heldout, args.spread)
        jaxvs.validate(train)
        jaxvs.validate(held)
    except (jaxvs.ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2)

    print(f"tuning {parametrization.size} scalars ({args.tune}) on {args.batch} plants "
          f"(±{args.spread:g} %, seed {args.seed}) under realistic_scenario(), stages "
          f"{args.horizon_list} s x {args.iters} iterations", flush=True)
    stages, lines = [], ["stage,horizon_s,iter,loss,n_masked,grad_norm,lr"]
    pz = parametrization
    res = None
    for k, obj in enumerate(objectives):
        def log(i, val, info, k=k):
            if not args.no_progress:
                tqdm.write(f"stage {k + 1} iter {i:3d}  J = {val:.5f}  "
                           f"masked = {int(info['n_masked'])}")

        res = tune(train, parametrization=pz, objective=obj, iters=args.iters, lr=args.lr,
                   schedule=args.schedule, clip=args.clip, mode=args.mode,
                   progress=not args.no_progress, callback=log)
        h = res.history
        for i in range(len(h["loss"])):
            lines.append(f"{k + 1},{obj.horizon:g},{i},{h['loss'][i]:.8g},{h['n_masked'][i]},"
                         f"{h['grad_norm'][i]:.6g},{h['lr'][i]:.6g}")
        stages.append({"horizon_s": obj.horizon, "loss": h["loss"], "n_masked": h["n_masked"],
                       "best_iter": res.best_iter, "mode": res.mode,
                       "compile_s": res.compile_s, "run_s": res.run_s,
                       "start": pz.gains_dict(pz.init), "best": res.gains,
                       "final": pz.gains_dict(res.final_params)})
        pz = dataclasses.replace(pz, init=res.params)  # the next stage starts from the best
    write_text(args.out / "loss_history.csv", "\n".join(lines) + "\n")

    paper = jax.tree_util.tree_map(np.asarray, base.gains)
    tuned = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64),
                                   parametrization.apply(res.params, base.gains))
    sets = {"paper": paper, "tuned": tuned}
    if args.slow is not None:  # what slowing the filter alone does
        sets["paper_slow_filter"] = paper.replace(b0=np.float64(args.slow[0]),
                                                  b1=np.float64(args.slow[1]))

    # Held-out plants and the nominal plant, both gain sets on the same plants and noise:
    # run 0 is the nominal plant, run i >= 1 held-out plant i - 1 (noise keyed by the run).
    t_eval = time.perf_counter()
    from jaxvs.sim.batch import broadcast

    plants = concat(broadcast(evalb, 1), held)
    rollouts = {}
    for name, g in sets.items():
        batch = plants.replace(gains=broadcast(g, args.heldout + 1))
        rollouts[name] = simulate_runs(lambda idx, b=batch: take(b, np.asarray(idx)),
                                       np.arange(args.heldout + 1), save_every=args.save_every,
                                       noise_seed=args.heldout_seed + 1)
    eval_s = time.perf_counter() - t_eval
    obj_eval = dataclasses.replace(objectives[-1], horizon=float(args.eval_duration))
    table = {name: _table(obj_eval, rollouts[name].metrics)
             | {"gains": _diagonals(g, parametrization.names)} for name, g in sets.items()}

    diagnosis, diag_timings = None, None
    if not args.no_diagnose:
        t_d = time.perf_counter()
        diagnosis, diag_timings = _diagnosis(evalb, paper, tuned, args.heldout_seed + 1)
        diag_timings = {**diag_timings, "wall_s": time.perf_counter() - t_d}

    nominal_runs = {}
    labels = {"paper": "paper gains", "tuned": "tuned gains",
              "paper_slow_filter": (f"paper gains, filter b0 {args.slow[0]:g}, b1 "
                                    f"{args.slow[1]:g}" if args.slow else "")}
    for name, r in rollouts.items():
        nominal_runs[labels[name]] = {
            "t": np.asarray(r.t)[0], "xi_err": np.asarray(r.xi_err)[0],
            "tau": np.asarray(r.tau)[0], "status": table[name]["nominal"]["status"],
            "t_fail": table[name]["nominal"]["t_fail"]}
    title = (f"realistic_scenario(), nominal plant, {args.eval_duration:g} s: the paper's gains "
             f"and gains tuned over horizons {args.horizons} s")
    _plot_before_after(nominal_runs, np.asarray(base.actuator.tau_max), title,
                       args.out / "tune_realistic_before_after.png", savefig)
    _plot_loss(stages, args.out / "tune_realistic_loss.png", savefig)
    write_json(args.out / "tuned_gains.json", _gains_json(tuned))

    summary = {
        "study": "tune_realistic",
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "scenario": "jaxvs.realistic_scenario()", "tuned": list(parametrization.names),
        "tuned_scalars": parametrization.size,
        "bounds": {s.name: [s.lower, s.upper] for s in parametrization.specs},
        "objective": {"w_ise": args.w_ise, "w_effort": args.w_effort, "w_zone": args.w_zone,
                      "diverged_loss": objectives[-1].diverged_loss,
                      "training_noise_seed": args.seed + 1},
        "evaluation": {"duration_s": args.eval_duration, "heldout_seed": args.heldout_seed,
                       "heldout_noise_seed": args.heldout_seed + 1, "n_heldout": args.heldout,
                       "objective_note": "the tuning objective's weights over the evaluation "
                                         "duration on the held-out plants, failed runs masked "
                                         "with the penalty",
                       "statistics_over": "held-out runs that did not fail"},
        "table": table, "diagnosis": diagnosis,
        "diagnosis_note": ("nominal plant, eval duration, the held-out noise key; each row "
                           "switches one effect of realistic_scenario() off (or swaps the "
                           "velocity filter b0, b1) with the paper's gains unless stated"),
        "stages": stages,
        "files": ["summary.json", "tuned_gains.json", "loss_history.csv",
                  "tune_realistic_before_after.png", "tune_realistic_loss.png"],
        "run_info": run_info() | {"eval_s": eval_s, "diagnosis": diag_timings,
                                  "total_s": time.perf_counter() - t_start,
                                  "argv": sys.argv[1:] if argv is None else list(argv)},
    }
    write_json(args.out / "summary.json", summary)

    print(f"\nheld-out plants (seed {args.heldout_seed}, n = {args.heldout}) and the nominal "
          f"plant, {args.eval_duration:g} s:")
    print(f"{'gains':>17} {'objective':>10} {'med ISE':>10} {'med maxe':>9} {'failed':>7} "
          f"{'nominal':>32}")
    for name, row in table.items():
        ise = row["ise"]["median"] if row["ise"] else float("nan")
        me = row["max_err"]["median"] if row["max_err"] else float("nan")
        nom = row["nominal"]
        nom_txt = nom["status"] + (f" at {nom['t_fail']:.2f} s" if nom["t_fail"] else "")
        print(f"{name:>17} {row['objective']:10.4g} {ise:10.4g} {me:9.3g} "
              f"{row['n_failed']:3d}/{row['n_heldout']:<3d} {nom_txt:>32}")
    if diagnosis:
        print("\ndiagnosis (nominal plant, paper gains unless stated):")
        for d in diagnosis:
            fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
            print(f"  {d['run']:54s} {d['status'][:32]:32s} "
                  + (f"t_fail {d['t_fail']:.2f} s" if d["t_fail"] is not None else
                     f"ISE {fmt(d['ise'], '.4g')}, max_err {fmt(d['max_err'], '.3g')}"))
    print(f"tuned gains: {table['tuned']['gains']}")
    print(f"wrote {args.out} ({time.perf_counter() - t_start:.0f} s; jax {jax.__version__})")
    return summary


if __name__ == "__main__":
    main()
