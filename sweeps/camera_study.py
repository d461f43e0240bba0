#!/usr/bin/env python
"""How the paper's controller degrades with the camera's frame rate and latency
(docs/model.md §11), over a Monte Carlo sample, with a digital controller.

Every grid point (frame rate, latency) runs the same Monte Carlo sample (common random
numbers: the same plants at every point). Frame rate and latency are array leaves, so all
points run in one compiled program per chunk (one per control period). Hardware
``realistic`` is the rest of jaxvs.realistic_scenario() (0.5 px noise, quantised 640 x 480 px
image, torque limits, friction); ``ideal`` changes only the camera timing of the paper's loop
(no noise unless --pixel-noise, no quantisation, unbounded image, no torque limits, no
friction). Frame periods and latencies must be whole numbers of control periods: at the
default 1 ms, 30 Hz (33.33 ms) is not; the default grid uses 25 Hz (40 ms) instead, and
--frame-rates 30.303 gives 33 ms frames. The grid is checked before anything is simulated.

Grid (--grid): ``cross`` (default) sweeps the frame rate at zero latency and the latency at
--latency-rate Hz; ``product`` runs every pair (needs a latency buffer of
ceil(latency x frame rate) + 1 frames for every run, at most 64, which costs time at high
frame rates). Every latency must be shorter than --duration.
The update form of the digital controller (--control-updates: rk4, rk4_held, euler; how its
states advance over a tick) is a study of its own per form, on the same plants.

Failed runs are re-run at dt/F (--check-step) and classed (jaxvs.studies.failures). Writes
into --out: summary.json (a row per frame rate and latency: median/p95 ISE and max error over
the runs that did not fail, failure rate, reasons and classes, the nominal plant's run;
host/device facts and timings under "run_info"), camera_study.csv (the rows), runs.csv (every
run), camera_study.png (error and failure rate against frame rate at zero latency and against
latency at --latency-rate Hz), camera_study_heatmap.png (--grid product), study_config.json
and chunks/ (resume data). With several update forms each form's files are in --out/FORM/,
and --out holds summary.json (every form), camera_study.csv (the rows of every form) and
camera_study_forms.png.

    python sweeps/camera_study.py --out results/camera                  # 9 points x 64 runs
    python sweeps/camera_study.py --out results/camera_ideal --hardware ideal
    python sweeps/camera_study.py --out results/camera_grid --grid product --runs 32
    python sweeps/camera_study.py --out results/camera_forms --control-updates rk4,rk4_held,euler
    python sweeps/camera_study.py --out results/camera_tuned \\
        --gains results/tune_realistic/tuned_gains.json
"""

import sys
import time
from pathlib import Path

from jaxvs import studies
from jaxvs.cli import args as cli
from jaxvs.sim.validation import MAX_FRAME_BUFFER
from jaxvs.studies import camera


def build_parser():
    p = cli.parser("camera_study.py", __doc__, out="results/camera_study", chunk=192,
                   scenarios=("paper", "contour", "wall"),
                   help={"scenario": "the task (default: paper)"})
    p.add_argument("--runs", type=cli.runs(), default=64,
                   help="Monte Carlo samples per grid point (the same at every point) "
                        "(default: 64)")
    p.add_argument("--frame-rates", type=cli.numbers(), default="1000,200,100,50,25",
                   help="camera frame rates, Hz (default: %(default)s)")
    p.add_argument("--latencies", type=cli.numbers(), default="0,10,20,40,60",
                   help=f"camera latencies, ms, each shorter than --duration (a frame arrives "
                        f"a latency after it is taken); a point's latency buffer, "
                        f"ceil(latency x frame rate) + 1 frames, holds at most "
                        f"{MAX_FRAME_BUFFER} (default: %(default)s)")
    p.add_argument("--grid", choices=("cross", "product"), default="cross",
                   help="cross: frame rates at zero latency and latencies at --latency-rate; "
                        "product: every pair (default: cross)")
    p.add_argument("--latency-rate", type=cli.positive, default=50.0,
                   help="frame rate of the latency sweep, Hz (default: 50)")
    p.add_argument("--hardware", choices=camera.HARDWARE, default="realistic",
                   help="the rest of realistic_scenario(), or the paper's ideal loop with only "
                        "the camera timing changed (default: realistic)")
    p.add_argument("--control-period", type=cli.positive, default=1e-3,
                   help="digital controller period, s; a multiple of --dt (default: 1e-3)")
    p.add_argument("--control-updates", type=cli.names(cli.CONTROL_UPDATES), default="rk4",
                   help="update forms of the digital controller (docs/model.md §11), each a "
                        "study of its own on the same plants: rk4, rk4_held, euler (default: "
                        "rk4)")
    p.add_argument("--pixel-noise", type=cli.nonnegative, default=None,
                   help="image noise, px std per frame (default: the hardware's, 0.5 px "
                        "realistic, 0 ideal)")
    p.add_argument("--model", choices=("plant", "default"), default="plant",
                   help="Monte Carlo sample: plant (m1, m2, lc1, lc2, I1, I2 uniform ±20 %%, "
                        "tip payload uniform [0, 1] kg) or default (jaxvs.studies."
                        "default_model: also theta_hat0, q0, path, obstacle, camera) "
                        "(default: plant)")
    p.add_argument("--spread", type=cli.nonnegative, default=1.0,
                   help="scale every spread of the sample (default: 1)")
    p.add_argument("--gains", type=Path, default=None,
                   help="JSON file of gains to use instead of the paper's ({name: value or "
                        "diagonal}, e.g. tuned_gains.json of sweeps/tune_realistic.py)")
    return p


def checks(a):
    msg = camera.period_problem(a.control_period, a.dt, a.duration)
    return [(msg is not None, f"argument --control-period: {msg}")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    with cli.errors(args):  # before any JAX work
        camera.check_timing(args.frame_rates + [args.latency_rate], args.latencies,
                            args.control_period)
        camera.check_latencies(args.frame_rates, args.latencies, args.duration, args.grid,
                               args.latency_rate)
        n = len(camera.camera_points(args.frame_rates, args.latencies, args.grid,
                                     args.latency_rate)[0])
        if n * args.runs > cli.RUNS_MAX:
            cli.fail(f"--runs {args.runs}: {n} grid points x {args.runs} runs = "
                     f"{n * args.runs} runs, more than the {cli.RUNS_MAX} of one study; give "
                     f"--runs <= {cli.RUNS_MAX // n}")
    is_main = cli.start(args)
    t0 = time.perf_counter()
    forms = args.control_updates
    with cli.errors(args):
        f, lat = camera.camera_points(args.frame_rates, args.latencies, args.grid,
                                      args.latency_rate)
        fb = camera.frame_buffer(f, lat, args.hardware)
        bases = {form: camera.base_scenario(
            args.hardware, task=cli.preset(args.scenario), duration=args.duration, dt=args.dt,
            dtype=args.dtype, control_period=args.control_period, frame_buffer=fb,
            pixel_noise=args.pixel_noise, gains_file=args.gains, control_update=form)
            for form in forms}
        model = camera.sample_model(args.model, args.spread)
        out = cli.prepare_out(args, command="camera_study")
        folder = {form: out if len(forms) == 1 else out / form for form in forms}
        done, budget = {}, args.max_chunks
        for form in forms:  # a study per form (a static field), the same plants
            grid, res, nominal = camera.run_camera_study(
                bases[form], f, lat, model, args.runs,
                **{**cli.study_options(args), "out_dir": folder[form], "max_chunks": budget})
            budget = None if budget is None else max(0, budget - res.chunks_run)
            cli.require_complete(res)
            # Every process takes part in the step check; process 0 alone writes.
            failures = studies.check_failures(grid, res, factor=args.check_step,
                                              chunk=args.chunk,
                                              progress=not args.no_progress and is_main,
                                              executor=cli.executor(args))
            done[form] = (grid, res, nominal, failures)
    if not is_main:
        return 0
    rows, summaries = {}, {}
    for form, (grid, res, nominal, failures) in done.items():
        rows[form] = camera.point_rows(grid, res, nominal, failures)
        title = (f"{args.hardware} hardware, control period {args.control_period * 1e3:g} ms, "
                 f"{form} update, {args.runs} plants per point ({args.model} sample), "
                 f"{args.duration:g} s"
                 + (f", gains {args.gains.name}" if args.gains else ", paper gains"))
        files = camera.write_form(folder[form], rows[form], grid, res, failures, title=title,
                                  latency_rate=args.latency_rate, product=args.grid == "product",
                                  plots=not args.no_plots)
        info = studies.reports.study_info(res, command=cli.command("camera_study.py", argv),
                                          t0=t0)
        summaries[form] = camera.write_summary(
            folder[form], rows[form], base=bases[form], result=res, failures=failures,
            hardware=args.hardware, control_period=args.control_period, frame_buffer=fb,
            gains_file=args.gains, model=args.model, spread=args.spread, runs=args.runs,
            seed=args.seed, grid_kind=args.grid, latency_rate=args.latency_rate,
            frame_rates=args.frame_rates, latencies_ms=args.latencies,
            zone_margin=args.zone_margin, check_step=args.check_step, files=files, info=info)
        print("\n".join(([f"control_update {form}:"] if len(forms) > 1 else [])
                        + camera.table_lines(rows[form])))
    if len(forms) > 1:
        camera.write_forms(out, rows, summaries, latency_rate=args.latency_rate,
                           plots=not args.no_plots, info=info)
    print(f"wrote {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
