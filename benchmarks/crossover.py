"""Where forward-mode tuning gradients stop paying: reverse against forward mode by batch and
the number of tuned scalars.

    python benchmarks/crossover.py                          # batches 4,16,64; p 4,10,26
    python benchmarks/crossover.py --batches 8,32 --tune Lambda,K --steps 500

For each batch size and gain set, :class:`jaxvs.tuning.BatchObjective` of the paper's
scenario (float32, ``--steps`` steps of 1 ms, the tuner's default ``checkpoint_every``) over
a batch of Monte Carlo plants (:func:`jaxvs.plant_batch`, seed 0, the tuner's kind of batch)
is compiled in ``mode="reverse"`` and ``mode="forward"``; both gradients are then timed in
turn (``--rounds`` rounds after a warm-up call, each calling both once, best kept;
``timing.round_robin``), so that their ratio compares
calls made seconds apart on a shared machine. Printed per row: ``batch``, ``p`` (tuned
scalars), ``batch x p``, both times, forward / reverse (below 1: forward mode is faster),
the lowest and highest ratio within a round, and the mode that ``mode="auto"`` picks
(``jaxvs.tuning.objective.AUTO_FORWARD_MAX``). The gradients of the two modes are checked
to agree first (relative 1e-3 of the largest entry).
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import numpy as np

import jaxvs
from jaxvs.tuning import BatchObjective, Objective, parametrize
from jaxvs.tuning.objective import AUTO_FORWARD_MAX

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from timing import ratio_spread, round_robin, span  # noqa: E402

SETS = ("Lambda,K", "Lambda,K,Mm,Bb,Kk", "Lambda,K,Mm,Bb,Kk,L,b0,b1,Gamma")  # p = 4, 10, 26


def _ints(ap, text, name):
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        vals = []
    if not vals or min(vals) < 1:
        ap.error(f"{name} must be a comma-separated list of integers >= 1, got {text!r}")
    return vals


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", default="4,16,64", help="batch sizes (default 4,16,64)")
    ap.add_argument("--tune", action="append", default=None,
                    help="a gain set, e.g. Lambda,K (repeatable; default: three sets, p = "
                         "4, 10 and 26)")
    ap.add_argument("--steps", type=int, default=500, help="steps of 1 ms (default 500)")
    ap.add_argument("--rounds", type=int, default=5, help="timing rounds (default 5)")
    args = ap.parse_args(argv)
    batches = _ints(ap, args.batches, "--batches")
    for name in ("steps", "rounds"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be an integer >= 1, got {getattr(args, name)}")
    sets = args.tune or list(SETS)
    base = jaxvs.paper_scenario(duration=args.steps * 1e-3, dtype="float32")
    objective = Objective(horizon=args.steps * 1e-3)
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, float32, {args.steps} steps, "
          f"checkpoint_every={objective.checkpoint_every} (None: every step's state stored "
          f"where it fits), {args.rounds} rounds; "
          f"auto picks forward while batch x p <= {AUTO_FORWARD_MAX}", flush=True)
    head = ("batch", "p", "batch*p", "reverse s", "forward s", "fwd/rev", "per round", "auto")
    print(" | ".join(head), flush=True)
    for tune in sets:
        par = parametrize(tune, base)
        for b in batches:
            batch = jaxvs.plant_batch(base, seed=0, n=b)
            objs = {m: BatchObjective(par, batch, objective, mode=m)
                    for m in ("reverse", "forward")}
            grads = {m: o.value_and_grad(par.init)[1] for m, o in objs.items()}  # compiles
            flat = {m: np.concatenate([np.ravel(v) for v in jax.tree_util.tree_leaves(g)])
                    for m, g in grads.items()}
            scale = np.abs(flat["reverse"]).max()
            if not np.allclose(flat["forward"], flat["reverse"], rtol=1e-3,
                               atol=1e-3 * scale):
                print(f"the two modes' gradients differ for {tune} at batch {b}",
                      file=sys.stderr)
                return 1
            best, _, rounds = round_robin({m: o.value_and_grad for m, o in objs.items()},
                                          par.init, reps=args.rounds)
            lo_hi = ratio_spread(rounds, "reverse")["forward"]
            rev, fwd = best["reverse"], best["forward"]
            p = par.size
            auto = "forward" if b * p <= AUTO_FORWARD_MAX else "reverse"
            print(" | ".join([str(b), str(p), str(b * p), f"{rev:.4f}", f"{fwd:.4f}",
                              f"{fwd / rev:.2f}", span(lo_hi), auto]),
                  flush=True)
            jax.clear_caches()
    return 0


if __name__ == "__main__":
    sys.exit(main())
