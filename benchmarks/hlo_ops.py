"""Count the arithmetic of the tuning objective's compiled programs: its forward pass and its
checkpointed reverse gradient (docs/performance.md, "Gradients").

    python benchmarks/hlo_ops.py
    XLA_FLAGS=--xla_disable_hlo_passes=fusion,multi_output_fusion python benchmarks/hlo_ops.py

The objective is ``bench.py``'s gradient row (``bench.tuning_objective``: float32, the paper
scenario over a batch of 64 payloads, 4 gains) over ``--steps`` steps (default 200). Counted
in XLA's optimised HLO text: the elementwise arithmetic, comparisons, selects and
conversions, each instruction once wherever it stands (a loop body is counted once, not per
iteration). With XLA's fusion passes off (the second command) each operation appears once;
with them, an operation that XLA copies into several kernels is counted in each, so the
ratio of the two counts is the duplication of the program.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

ARITH = ("add", "multiply", "subtract", "divide", "negate", "select", "maximum", "minimum",
         "compare", "sine", "cosine", "exponential", "log", "sqrt", "rsqrt", "power", "tanh",
         "atan2", "abs", "and", "or", "not", "is-finite", "round-nearest-even", "floor",
         "convert")


def arithmetic(hlo_text):
    """Number of arithmetic instructions (``ARITH``) in an HLO module's text."""
    ops = collections.Counter(re.findall(r"= \S+ ([\w\-]+)\(", hlo_text))
    return sum(ops[k] for k in ARITH)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="steps of 1 ms (default 200)")
    ap.add_argument("--checkpoint-every", type=int, default=50,
                    help="the gradient's segment in steps (default 50)")
    args = ap.parse_args(argv)
    for name, v in (("--steps", args.steps), ("--checkpoint-every", args.checkpoint_every)):
        if v < 1:
            ap.error(f"{name} must be an integer >= 1, got {v}")
    import jaxvs
    from bench import tuning_objective

    b, n = 64, args.steps
    objective, x = tuning_objective(b, n)
    c = args.checkpoint_every
    counts = {}
    for name, f in (("forward pass", lambda v: objective(v, 0)),
                    (f"reverse, checkpoint_every={c}", jax.grad(lambda v: objective(v, c)))):
        comp = jax.jit(f, compiler_options=jaxvs.compiler_options()).lower(x).compile()
        counts[name] = arithmetic(comp.as_text())
    flags = os.environ.get("XLA_FLAGS", "") or "(none)"
    print(f"jaxvs {jaxvs.__version__}, jax {jax.__version__}, batch {b}, {n} steps, "
          f"XLA_FLAGS {flags}")
    base = counts["forward pass"]
    for name, k in counts.items():
        print(f"  {name:32s} {k:7d} arithmetic instructions  ({k / base:.2f} x forward)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
