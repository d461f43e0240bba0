#!/usr/bin/env python
"""Which uncertainty matters: global Sobol' indices and exact local sensitivities of the
study metrics (jaxvs.analysis.sensitivity), on the paper scenario and on the realistic preset.

For each preset: the Sobol' first-order and total indices (scipy.stats.sobol_indices,
Saltelli 2010, with BCa bootstrap intervals) of ise, effort, zone_penalty, max_err,
min_clearance, max_tau, param_error and failed (status != 0) with respect to every scalar
uncertain quantity, from --runs base samples (a power of two; --runs x (d + 2) closed-loop
runs); per-run exact gradients of the metrics (jax.jacfwd through simulate, vmapped) on a
Monte Carlo sample of --runs runs (--design), ranked by mean |d metric/dx| x std(x) and
compared with the Sobol' ranking (Spearman); and the quantities that separate failed from
healthy runs (two-sample KS statistic, with the start clearance as a derived quantity).
A failed run's metric values are the worst end of the range of the first Sobol' matrix's
healthy runs (healthy values are kept as they are); starts are kept outside the obstacle's
zone as in the Monte Carlo studies (--free-starts: as drawn); see
jaxvs/analysis/sensitivity.py.

Presets (jaxvs.analysis.sensitivity_study): "paper" is jaxvs.paper_scenario() (--scenario:
or another task of the continuous loop) under jaxvs.studies.default_model(); "realistic" is
the same task on the hardware of jaxvs.realistic_scenario() (1 kHz digital control, 50 Hz
camera, 20 ms latency, 0.5 px noise, quantisation, field of view, torque limits, friction;
--control-update: how the controller's states advance over a tick) under the default model
plus joint friction +-50 % (the sensor timing stays fixed: latency and frame period must
remain multiples of the control period), with the velocity filter retuned to the camera
(--realistic-filter; the preset's own b0 = 4e4, b1 = 400 lose the object in every run at
about 2 s).

Writes into --out: summary.json ("sobol", "gradient_ranking", "rank_agreement",
"failure_drivers" per preset; config, seed, version, timings and host facts under
"run_info"), samples_<preset>.npz (the quantities and metrics of the Sobol' A and B runs;
the gradient sample's quantities, metrics, Jacobians and status), sensitivity_<preset>.png
(Sobol' indices with intervals) and gradient_<preset>.png (gradient ranking beside the total
indices).

    python sweeps/sensitivity.py --out results/sensitivity           # 128 samples x 8 s
    python sweeps/sensitivity.py --out results/sens256 --runs 256 --seed 0
    python sweeps/sensitivity.py --out results/sens_paper --preset paper --duration 20
    python sweeps/sensitivity.py --out results/sens_euler --realistic --control-update euler
    python sweeps/sensitivity.py --out results/sens3 --scenario three_link --runs 32

A planar arm (--scenario three_link, docs/model.md §14) has the paper preset only (the
realistic hardware is the paper's two joints'), under the default model in the arm's fields
(jaxvs.studies.arm_default_model).
"""

import sys
import time

from jaxvs.analysis import sensitivity as sens
from jaxvs.analysis import sensitivity_study as study
from jaxvs.cli import args as cli
from jaxvs.presets import ARM_SCENARIOS

PRESETS = study.PRESETS


# The most Sobol' base samples (the power of two below the 1e8 runs of a study,
# jaxvs._checks.RUNS_MAX); the study also checks its largest call, n x d runs for d sampled
# quantities, before it runs (jaxvs.analysis.sensitivity.sobol_study).
RUNS_MAX = 2**26


def build_parser():
    p = cli.parser(
        "sensitivity.py", __doc__, out="results/sensitivity",
        scenarios=("paper", "contour", "wall", "three_link"), duration=8.0, chunk=128,
        options=("seed", "duration", "dt", "dtype", "chunk", "no-progress", "no-plots",
                 "host-devices", "control-update"),
        help={"seed": f"seed of the Sobol' design, the bootstrap, the Monte Carlo sample and "
                      f"the pixel noise, 0 to {cli.SEED_MAX} (default: 0)",
              "scenario": "the task of both presets: paper, contour, wall, or three_link "
                          "(a planar arm: the paper preset only) (default: paper)",
              "duration": "simulated time per run, s (default: 8 s, the first obstacle pass "
                          "and the start of the second lap; the paper runs 20 s)",
              "chunk": "runs per compiled call of the Sobol' runs (default: %(default)s)",
              "no-progress": "no progress bars",
              "control-update": "the realistic preset's update form of the digital controller "
                                "(docs/model.md §11): rk4, rk4_held or euler (default: rk4)"})
    p.add_argument("--runs", type=cli.integer(2, cap=RUNS_MAX, why=(
                       "a power of two; the Sobol' study runs --runs x (d + 2) closed loops")),
                   default=128,
                   help=f"Sobol' base samples n, a power of two up to {RUNS_MAX} (2**26): "
                        f"n (d + 2) runs per preset; also the size of the gradient sample "
                        f"(default: %(default)s)")
    p.add_argument("--design", choices=("random", "lhs", "sobol"), default="sobol",
                   help="sampling design of the gradient sample: keyed random draws, Latin "
                        "hypercube or scrambled Sobol' (default: sobol)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", choices=(*PRESETS, "both"), default=None,
                   help="which scenario(s) to analyse (default: both; paper for --scenario "
                        "three_link)")
    g.add_argument("--realistic", action="store_const", const="realistic", dest="preset",
                   help="the realistic preset only (same as --preset realistic)")
    p.add_argument("--realistic-filter", default="2500,100", metavar="B0,B1",
                   help="velocity-filter gains b0 (1/s^2), b1 (1/s) of the realistic preset "
                        "(default: 2500,100, a double pole at -50 rad/s; 40000,400 keeps the "
                        "preset's own)")
    p.add_argument("--free-starts", action="store_true",
                   help="Sobol' runs start as drawn, also inside the obstacle's r-zone (default: "
                        "starts kept outside it, as in the Monte Carlo studies)")
    p.add_argument("--spread", type=cli.nonnegative, default=1.0,
                   help="scale every spread of the uncertainty models (default: 1)")
    p.add_argument("--confidence", type=cli.number(0, strict=True), default=0.95,
                   help="confidence level of the bootstrap intervals (default: 0.95)")
    p.add_argument("--resamples", type=cli.integer(2), default=999,
                   help="bootstrap resamples (default: 999)")
    p.add_argument("--jac-chunk", type=cli.chunk_size(), default=64,
                   help="runs per compiled call of the gradient runs (default: %(default)s)")
    return p


def checks(a):
    arm = a.scenario in ARM_SCENARIOS
    if a.preset is None:
        a.preset = "paper" if arm else "both"
    a.presets = PRESETS if a.preset == "both" else (a.preset,)
    n, a.filter = a.runs, None
    out = [("realistic" in a.presets and arm,
            f"argument --preset: the realistic preset puts the paper arm's hardware (torque "
            f"limits and friction of two joints, docs/model.md §11) on the task, and "
            f"--scenario {a.scenario} is a planar arm (docs/model.md §14); give --preset paper"),
           (n & (n - 1) != 0,
            f"argument --runs: must be a power of two >= 2 (Sobol' balance), got {n}"),
           (a.confidence >= 1, f"argument --confidence: must lie in (0, 1), got {a.confidence:g}"),
           (a.control_update is not None and "realistic" not in a.presets,
            "argument --control-update: the paper preset runs the continuous loop; give "
            + (f"another --scenario (--scenario {a.scenario}, a planar arm, has the paper "
               f"preset only)" if arm else "--preset realistic or both"))]
    try:
        a.filter = tuple(float(v) for v in a.realistic_filter.split(","))
        b0, b1 = a.filter
    except ValueError:
        return out + [(True, f"argument --realistic-filter: must be B0,B1 (two numbers), got "
                             f"{a.realistic_filter!r}")]
    return out + [(not (b0 > 0 and b1 > 0 and max(b0, b1) < float("inf")),
                   f"argument --realistic-filter: the gains must be positive finite numbers, "
                   f"got {a.realistic_filter!r}")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    cli.start(args)
    t0 = time.perf_counter()
    with cli.errors(args):
        presets = {name: study.preset(name, task=cli.preset(args.scenario),
                                      duration=args.duration, dt=args.dt, dtype=args.dtype,
                                      spread=args.spread, filter=args.filter,
                                      control_update=args.control_update)
                   for name in args.presets}  # every scenario and model built and validated
        for base, model, _ in presets.values():
            cli.named(f"--runs {args.runs}", sens.check_sobol_size, args.runs,
                      len(model.dimension_labels(base)))
            study.with_design(model, args.design, args.runs).sample(base, args.seed,
                                                                    list(range(min(args.runs, 2))))
        out = cli.prepare_out(args, command="sensitivity")
        blocks, files = {}, ["summary.json"]
        for name, (base, model, text) in presets.items():
            block, sob, loc, arrays = study.analyse(
                base, model, args.runs, seed=args.seed, chunk=args.chunk,
                jac_chunk=args.jac_chunk, condition_starts=not args.free_starts,
                confidence=args.confidence, n_resamples=args.resamples, design=args.design,
                progress=not args.no_progress)
            blocks[name] = {"setup": text, **block}
            files += study.write_preset(out, name, block, sob, loc, arrays,
                                        plots=not args.no_plots)
            print("\n".join(study.report_lines(name, block)))
        info = cli.run_info(argv, command=cli.command("sensitivity.py", argv),
                            timings={**{k: v["timings"] for k, v in blocks.items()},
                                     "wall_s": time.perf_counter() - t0})
        config = {k: v for k, v in vars(args).items() if k not in ("distributed", "presets")}
        config["presets"] = list(args.presets)
        config["models"] = {k: presets[k][1].describe() for k in presets}
        study.write_summary(out, blocks, config=config, seed=args.seed, files=files, info=info)
    print(f"wrote {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
