#!/usr/bin/env python
"""The paper's gains on real hardware (jaxvs.realistic_scenario: 1 kHz digital controller,
50 Hz camera with 20 ms latency, 0.5 px noise, quantised 640 x 480 px image, torque limits,
friction) against gains tuned for it by the gradient tuner.

The tuner (jaxvs.tuning, forward-mode gradients through the sampled-data loop) tunes the
velocity filter (b0, b1), Lambda, K and the impedance diagonals (Mm, Bb, Kk) on a batch of
training plants (masses, centres of gravity and inertias ±--spread %), each with a fixed
sample of pixel noise, in stages of growing horizon (--horizons), each stage starting from the
previous one's best gains (jaxvs.tuning.staged). The paper's gains lose the object out of
view at about 2 s, so over a horizon past that every run fails, is masked (with the
objective's penalty) and gives no gradient: the first stage stops short of it (1.5 s), the
second (6 s) includes the obstacle encounter (r-zone entry at ~4.9 s, exit at ~5.7 s) so that
the impedance gains see a gradient. The digital controller's states advance over a tick by the
update form --control-update (rk4, rk4_held, euler; docs/model.md §11); --tune-control-updates
also tunes over several forms at once (the objective the mean over the forms' batches) and
reports what that costs in the objective against the gains tuned under one form.

The gain sets then run the nominal plant and held-out plants (another seed, another noise
sample) over --eval-duration s, under each update form of --eval-control-updates on the same
plants. With --diagnose (default) the nominal run of the paper's gains is repeated with one
effect of the hardware switched off at a time, and with the filters of the two gain sets
swapped, to tell what makes it fail, under each form of --diagnose-control-updates.

Writes to --out: summary.json (a table per gain set: objective, ISE, max error, failures on
the held-out plants, the nominal run, the gains; the same per update form; the diagnosis;
training history; timings and host facts under run_info), tuned_gains.json ({gain: value},
readable by sweeps/camera_study.py --gains), loss_history.csv, tune_realistic_before_after.png
(image error and torques over time for the nominal plant) and tune_realistic_loss.png.

    python sweeps/tune_realistic.py --out results/tune_realistic
    python sweeps/tune_realistic.py --out results/tr_long --horizons 1.5,6,12 --iters 30 --batch 8
    python sweeps/tune_realistic.py --out results/tr_forms --tune-control-updates rk4,rk4_held,euler
"""

import sys
import time

import jaxvs
from jaxvs import tuning
from jaxvs.cli import args as cli
from jaxvs.tuning import staged

FORMS = cli.CONTROL_UPDATES


def build_parser():
    p = cli.parser("tune_realistic.py", __doc__, out="results/tune_realistic",
                   scenarios=("paper", "contour", "wall"), options=("seed", "control-update"),
                   help={"scenario": "the task, on the realistic hardware (default: paper)",
                         "seed": f"seed of the training plants, 0 to {cli.SEED_MAX}; their "
                                 f"noise uses seed + 1 (default: 0)",
                         "control-update": "the update form the gains are tuned under "
                                           "(docs/model.md §11): rk4, rk4_held or euler "
                                           "(default: rk4)"})
    p.add_argument("--heldout-seed", type=cli.seed, default=None,
                   help="seed of the held-out plants; their noise uses it + 1 (default: seed + "
                        "1000)")
    p.add_argument("--horizons", type=cli.numbers(positive=True), default="1.5,6",
                   help="tuning stages: simulated seconds per run in each (default: %(default)s)")
    p.add_argument("--iters", type=cli.integer(1), default=40,
                   help="gradient steps per stage (default: %(default)s)")
    cli.plant_options(p, batch=4, heldout=16)
    p.add_argument("--tune", default="b0,b1,Lambda,K,Mm,Bb,Kk",
                   help="gains to tune (Lambda, K, Gamma, L, Mm, Bb, Kk, b0, b1, or a leaf of "
                        "the control law by its dotted name, e.g. controller.K) (default: "
                        "%(default)s)")
    cli.optimizer_options(p, "log-gain units")
    cli.objective_options(p, remat="ticks")
    p.add_argument("--tune-control-updates", type=cli.names(FORMS), default=None,
                   help="also tune over these update forms at once (at least two; the "
                        "objective is the mean over the forms' batches of the same plants) "
                        "and report the cost against the gains tuned under --control-update")
    p.add_argument("--eval-control-updates", type=cli.names(FORMS), default=",".join(FORMS),
                   help="update forms the gain sets are evaluated under on the held-out "
                        "plants (default: %(default)s)")
    p.add_argument("--diagnose-control-updates", type=cli.names(FORMS), default=None,
                   help="update forms of the diagnosis (default: --control-update's)")
    p.add_argument("--eval-duration", type=cli.positive, default=20.0,
                   help="seconds of the held-out and nominal runs (default: the paper's 20)")
    p.add_argument("--save-every", type=cli.integer(1), default=10,
                   help="trajectory decimation of the nominal runs, ticks (default: 10)")
    p.add_argument("--slow-filter", default="2500,100", metavar="B0,B1",
                   help="also evaluate the paper's gains with only the velocity filter changed "
                        "to these b0, b1 (default: a double pole at -50 rad/s; 'none': skip)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--no-diagnose", action="store_true",
                   help="skip the runs that switch one hardware effect off at a time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def checks(a):
    out = cli.heldout_seed(a)
    a.slow = None
    if a.slow_filter.strip().lower() != "none":
        try:
            a.slow = cli.numbers(positive=True)(a.slow_filter)
        except Exception as exc:  # argparse.ArgumentTypeError: the message says what
            return out + [(True, f"argument --slow-filter: {exc}")]
        out.append((len(a.slow) != 2, f"argument --slow-filter: must be B0,B1 or none, got "
                                      f"{a.slow_filter!r}"))
    a.form = a.control_update or "rk4"
    a.diagnose_forms = a.diagnose_control_updates or (a.form,)
    return out + [(a.tune_control_updates is not None and len(a.tune_control_updates) < 2,
                   "argument --tune-control-updates: give at least two update forms (one form "
                   "is --control-update)"),
                  (a.no_diagnose and a.diagnose_control_updates is not None,
                   "argument --diagnose-control-updates: not allowed with --no-diagnose")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    cli.start(args)
    t_start = time.perf_counter()
    # Everything is checked before anything compiles: the stage and evaluation scenarios, the
    # update forms, the parametrisation (bounds, starting values) and the objectives.
    with cli.errors(args):
        out = cli.prepare_out(args, command="tune_realistic")
        base = jaxvs.presets.hardware_scenario(cli.preset(args.scenario), dtype=args.dtype)
        if args.control_update is not None:
            base = cli.control_update(base, args.form, f"--control-update {args.form}")
        for opt, hs in (("--horizons", args.horizons), ("--eval-duration", [args.eval_duration])):
            for h in hs:
                cli.named(f"{opt} {h:g}", jaxvs.validate, base.replace(duration=float(h)))
        if args.slow is not None:
            b0, b1 = args.slow
            cli.named(f"--slow-filter {args.slow_filter}", jaxvs.validate,
                      base.replace(gains=base.gains.replace(b0=b0, b1=b1)))
        pz = cli.named(f"--tune {args.tune!r}", tuning.parametrize, args.tune, base,
                       dtype=args.dtype)
        objectives = [tuning.Objective(w_ise=args.w_ise, w_effort=args.w_effort,
                                       w_zone=args.w_zone, horizon=float(h),
                                       checkpoint_every=args.checkpoint_every,
                                       noise_seed=args.seed + 1).check() for h in args.horizons]
        run = staged.RealisticTuning(
            base, pz, objectives, seed=args.seed, heldout_seed=args.heldout_seed,
            batch=args.batch, heldout=args.heldout, spread=args.spread,
            eval_duration=args.eval_duration, slow_filter=args.slow,
            tune_forms=args.tune_control_updates, eval_forms=args.eval_control_updates,
            diagnose_forms=None if args.no_diagnose else args.diagnose_forms,
            task=cli.SCENARIOS[args.scenario])  # every scenario built and validated
        print(run.header(args.iters), flush=True)
        run.tune(iters=args.iters, lr=args.lr, schedule=args.schedule, clip=args.clip,
                 mode=args.mode, progress=not args.no_progress)
        run.evaluate(save_every=args.save_every)
        run.diagnose()
        info = cli.run_info(argv, total_s=time.perf_counter() - t_start)
        text = ",".join(f"{h:g}" for h in args.horizons)
        run.write(out, config={**vars(args), "horizons": text, "horizon_list": args.horizons},
                  title=f"{run.base_text}, nominal plant, {args.eval_duration:g} s: the paper's "
                        f"gains and gains tuned over horizons {text} s", info=info)
        print("\n".join(run.lines()))
        print(f"wrote {out} ({time.perf_counter() - t_start:.0f} s; jax {info['jax']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
