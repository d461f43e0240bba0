#!/usr/bin/env python
"""Compare the paper's adaptive law with the controllers of docs/model.md §12
(jaxvs.model.baselines).

Every controller (adaptive, known_dynamics, fixed_model, no_sigma_mod, ibvs) runs at every
object speed (path.omega, --speeds) in two settings, the paper's ideal loop
(paper_scenario) and the realistic one (realistic_scenario: 1 kHz digital controller, 50 Hz
camera with 20 ms latency, 0.5 px noise, quantised 640 x 480 image, torque limits, joint
friction), over a Monte Carlo sample of --runs plants: m1, m2, lc1, lc2, I1, I2 each uniform
+-20 % and a tip payload uniform in [0, 1] kg. Plant j is the same sample for every
controller, speed and setting (common random numbers); everything else is the nominal
scenario, so the controller's prior theta_hat(0) = 0.6 theta of the nominal plant (the true
plant's theta for known_dynamics). Pixel noise (realistic) is keyed by the run's index in its
study (noise seed --seed + 1). The realistic setting runs once per update form of the
digital controller (--control-updates: rk4, rk4_held, euler), as the settings realistic
(rk4) and realistic-FORM, on the same plants.

Runs last 30 s by default (--duration): the object enters the obstacle's r-zone at
5.1 rad of its circle, i.e. after 20 s at 0.25 rad/s, so shorter runs would leave the
slowest speed without an obstacle pass.

The five controllers are instances of the controller interface (jaxvs.Controller: the paper's
jaxvs.AdaptiveLaw with three parameter presets, and jaxvs.IBVS). One study
(jaxvs.studies.compare) per static structure of the laws, each resumable in its own subfolder
of --out: ideal-adaptive-family (the four AdaptiveLaw instances in one compiled program),
ideal-ibvs, realistic-adaptive-family, realistic-ibvs (and realistic-FORM-...).
Failed runs are re-run at dt/F (--check-step, pixel noise keyed as in the study) and classed
(jaxvs.studies.failures). With --distributed every process runs every study and step check;
process 0 alone writes.

Writes into --out: summary.json ("controllers": per controller, per setting, per speed:
ISE and max error after the transient (median, p95), min clearance (min, median), peak
torque (median, p95), over the runs that did not fail; failure rate, step-checked
controller-divergence rate, failure classes and reasons; config, seed, version, run_info),
runs.csv (every run), compare_controllers.png, and the study folders.

    python sweeps/compare_controllers.py --runs 16 --out results/compare
    python sweeps/compare_controllers.py --out results/compare --resume        # after Ctrl-C
    python sweeps/compare_controllers.py --settings realistic --set realistic:sensor.latency=0
    python sweeps/compare_controllers.py --settings realistic --control-updates rk4,rk4_held,euler
"""

import sys
import time

import jaxvs
from jaxvs import studies
from jaxvs.cli import args as cli
from jaxvs.studies import compare


def build_parser():
    p = cli.parser("compare_controllers.py", __doc__, out="results/compare_controllers",
                   chunk=200, duration=compare.DEFAULT_DURATION,
                   scenarios=("paper", "contour", "wall"),
                   help={"scenario": "the task of both settings (default: paper)",
                         "duration": f"simulated time per run, s (default: "
                                     f"{compare.DEFAULT_DURATION:g} s, so that the slowest "
                                     f"default speed, 0.25 rad/s, also passes the obstacle's "
                                     f"r-zone, at 20-24 s; the paper's runs are 20 s)"})
    p.add_argument("--runs", type=cli.runs(), default=16,
                   help="plants of the Monte Carlo sample (runs per controller, speed and "
                        "setting) (default: %(default)s)")
    p.add_argument("--speeds", default=",".join(f"{w:g}" for w in compare.DEFAULT_SPEEDS),
                   help="comma-separated object speeds path.omega, rad/s (default: "
                        "%(default)s)")
    p.add_argument("--controllers", type=cli.names(compare.CONTROLLERS),
                   default=",".join(compare.CONTROLLERS),
                   help="comma-separated subset of the controllers (default: all five)")
    p.add_argument("--settings", type=cli.names(compare.SETTINGS),
                   default=",".join(compare.SETTINGS),
                   help="comma-separated subset of ideal, realistic (default: both)")
    p.add_argument("--control-updates", type=cli.names(cli.CONTROL_UPDATES), default="rk4",
                   help="update forms of the realistic setting's digital controller "
                        "(docs/model.md §11), each a setting of its own on the same plants: "
                        "rk4, rk4_held, euler (default: rk4)")
    p.add_argument("--set", action="append", default=[], metavar="[SETTING:]FIELD=VALUE",
                   dest="overrides",
                   help="replace a field of the base scenario of both settings (or of SETTING "
                        "only), e.g. realistic:sensor.latency=0, controller.K=200,0,0,200 or "
                        "controller.L=diag:0.5 (the paper's law's gains; also by their older "
                        "names gains.K, gains.L) (one value, broadcast, or one per component; "
                        "diag: sets a square matrix's diagonal); repeatable; to check an "
                        "explanation by switching its cause off")
    return p


def checks(a):
    return [(a.control_updates != ("rk4",) and "realistic" not in a.settings,
             "argument --control-updates: the ideal setting runs the continuous loop (no "
             "digital controller); give --settings realistic or ideal,realistic")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    with cli.errors(args):  # the lists and overrides, before any JAX work
        speeds = compare.parse_speeds(args.speeds)
        controllers, settings = args.controllers, args.settings
        overrides = [compare.parse_override(t) for t in args.overrides]
    is_main = cli.start(args)
    t0 = time.perf_counter()
    with cli.errors(args):
        plan = compare.make_studies(settings=settings, controllers=controllers, speeds=speeds,
                                    runs=args.runs, seed=args.seed, overrides=overrides,
                                    control_updates=args.control_updates,
                                    task=cli.preset(args.scenario), duration=args.duration,
                                    dt=args.dt, dtype=args.dtype)
        out = cli.prepare_out(args, command="compare_controllers")
        compare.check_before_running(plan, out, chunk=args.chunk, check_step=args.check_step,
                                     resume=args.resume, overwrite=args.overwrite)
        results = compare.run_comparison(plan, out, chunk=args.chunk, resume=args.resume,
                                         overwrite=args.overwrite, max_chunks=args.max_chunks,
                                         progress=not args.no_progress,
                                         executor=cli.executor(args))
        cli.require_complete(*results.values())
        # Every process takes part in the step checks (studies over every device); process 0
        # alone writes. The re-runs at dt/F draw the pixel noise of the study's own runs.
        t1 = time.perf_counter()
        failures = {name: studies.check_failures(st, results[name], factor=args.check_step,
                                                 chunk=args.chunk,
                                                 progress=not args.no_progress and is_main,
                                                 executor=cli.executor(args))
                    for name, st in plan}
        t_check = time.perf_counter() - t1
    if not is_main:
        return 0
    names = list(dict.fromkeys(st.setting for _, st in plan))
    sets = f", with {'; '.join(args.overrides)}" if args.overrides else ""
    info = cli.run_info(None, command=cli.command("compare_controllers.py", argv),
                        timings={"studies_s": t1 - t0, "step_check_s": t_check,
                                 "wall_s": time.perf_counter() - t0})
    config = {"runs": args.runs, "speeds": list(speeds), "controllers": list(controllers),
              "settings": list(settings), "duration_s": args.duration, "dt_s": args.dt,
              "dtype": args.dtype, "check_step": args.check_step,
              "zone_margin_m": args.zone_margin, "overrides": list(args.overrides),
              "plant_model": compare.PLANT_MODEL_TEXT,
              "noise": f"pixel noise keyed by the run's index in its study, noise seed "
                       f"{args.seed + 1} (run_study's noise_seed)",
              "base_scenarios": {st.setting: jaxvs.sim.scenario.scenario_to_dict(st.base)
                                 for _, st in plan},
              "statistics": "over the runs that did not fail (status 0); failure_rate: "
                            "runs that failed at dt; controller_divergence_rate: runs that "
                            "still fail at dt/check_step",
              "control_updates": list(args.control_updates), "scenario": args.scenario}
    print("\n".join(compare.write_comparison(
        out, plan, results, failures, controllers=controllers, speeds=speeds, settings=names,
        config=config, zone_margin=args.zone_margin, plots=not args.no_plots, info=info,
        seed=args.seed, title=f"{args.runs} plants per point, {args.duration:g} s runs{sets} "
                              f"(median solid, p95 dotted, over runs that did not fail)")))
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
