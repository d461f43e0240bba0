#!/usr/bin/env python
"""Section 5 of the paper checked over a Monte Carlo sample of plants and a sweep of gains.

For every sweep point (one at a time around the paper's gains: K, Lambda, and the velocity
filter's bandwidth w with a double pole at -w, b0 = w², b1 = 2w) the same sample of true
plants (m1, m2, lc1, lc2, I1, I2 uniform ±20 %, a tip payload uniform in [0, 1] kg; the
controller's prior and everything else nominal) is simulated as one jax.vmap batch of
simulate (float64, RK4 1 ms) and analysed with jaxvs.analysis.theory: late-time V and |e| against
the predicted bounds of eq. (30), envelope violations, eps against the paper's eps_paper,
and how each moves with the gains, the filter and the inertia (Remark 2). Also measures how
the eq. (21) residual along the saved run scales with dt (nominal plant, 3.5 s). The
library: jaxvs.analysis.theory_study.

Writes into --out: summary.json (config, seed, version, run_info, per sweep point and
trends), runs.npz (the per-run summaries, [point, run]), theory_measured_vs_predicted.png
and theory_envelopes.png.

    python sweeps/theory_check.py --out results/theory_check
    python sweeps/theory_check.py --out /tmp/tc --runs 8 --duration 6 --no-progress
    python sweeps/theory_check.py --out results/theory_contour --scenario contour
"""

import os
import sys

from jaxvs import studies
from jaxvs.analysis import theory_study
from jaxvs.cli import args as cli

DT = theory_study.DT


def build_parser():
    p = cli.parser("theory_check.py", __doc__, out="results/theory_check",
                   scenarios=("paper", "contour", "wall"), options=("seed",),
                   help={"seed": f"PRNG seed of the plant sample, 0 to {cli.SEED_MAX} (default: "
                                 f"%(default)s)"})
    p.add_argument("--runs", type=cli.integer(1, 100_000), default=192,
                   help="plants in the Monte Carlo sample, simulated at every sweep point "
                        "(default: %(default)s)")
    p.add_argument("--duration", type=cli.number(4.0, strict=True), default=20.0,
                   help="simulated time per run, s, a whole number of 1 ms steps, > 4 (past "
                        "the 2 s transient, with a late window) (default: %(default)g)")
    p.add_argument("--save-every", type=cli.integer(1), default=10,
                   help="save (and analyse) every k-th state (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def checks(a):
    n = round(a.duration / DT)
    return [(abs(n * DT - a.duration) > 1e-9 * a.duration,
             f"argument --duration: must be a whole number of {DT * 1e3:g} ms steps, got "
             f"{a.duration:g}"),
            (n // a.save_every < 40,
             f"argument --save-every: {a.save_every} leaves {n // a.save_every} saved samples "
             f"over {a.duration:g} s; at least 40 are needed (a late window of >= 10)")]


def main(argv=None):
    args = cli.parse(build_parser(), argv, checks)
    cli.start(args, x64=True)
    with cli.errors(args):
        out = cli.prepare_out(args, command="theory_check")
        base = cli.scenario(args, dt=DT, dtype="float64")
        sweep = theory_study.theory_sweep(base, studies.plant_model(), args.runs,
                                          seed=args.seed, save_every=args.save_every,
                                          progress=not args.no_progress,
                                          make=cli.preset(args.scenario))
        sweep.write(out, run_info=cli.run_info(argv))
    if not args.no_progress:
        print(f"wrote {out}/summary.json ({sweep.timings['total_s']:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(main())
