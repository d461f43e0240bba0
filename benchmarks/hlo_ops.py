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

The gradient's count is also split by the part of the reverse pass each instruction belongs
to, read from its ``op_name`` (the JAX transformations it came from): the forward pass, each
segment's recomputation (``checkpoint_every``), each step's rematerialisation inside it, and
the transposed step; with fusion off, each part's count is its arithmetic once.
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


OPCODE = re.compile(r"= \S+ ([\w\-]+)\(")  # an HLO instruction's opcode


def arithmetic(hlo_text):
    """Number of arithmetic instructions (``ARITH``) in an HLO module's text."""
    ops = collections.Counter(OPCODE.findall(hlo_text))
    return sum(ops[k] for k in ARITH)


# The parts of a checkpointed reverse pass (``simulate(..., checkpoint_every > 0)``: a scan
# over segments, each ``jax.checkpoint``-ed, of a scan over steps, each rematerialised), by
# the path of JAX transformations in an instruction's ``op_name``: tested in this order.
PHASES = (("step rematerialised", "checkpoint/while/body/closed_call/checkpoint/"
                                  "rematted_computation"),
          ("segment recomputed", "checkpoint/rematted_computation/while"),
          ("transposed step", "checkpoint/while/body/closed_call/checkpoint/"))
# every part, in the order of the reverse pass
PARTS = ("forward pass", "segment recomputed", "step rematerialised", "transposed step",
         "outside the steps")


def phase(op_name):
    """The part of a checkpointed reverse pass that an instruction with this ``op_name``
    belongs to (``PHASES``): ``"forward pass"`` outside the transposition, ``"outside the
    steps"`` for the transposition's other instructions."""
    if "transpose(" not in op_name:
        return "forward pass"
    tail = op_name.split("transpose(", 1)[1]
    return next((name for name, path in PHASES if path in tail), "outside the steps")


def by_phase(hlo_text):
    """Arithmetic instructions (``ARITH``) of an HLO module's text by :func:`phase`."""
    out = collections.Counter()
    for line in hlo_text.splitlines():
        m = OPCODE.search(line)
        if m and m.group(1) in ARITH:
            name = re.search(r'op_name="([^"]*)"', line)
            out[phase(name.group(1) if name else "")] += 1
    return dict(out)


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
    counts, texts = {}, {}
    for name, f in (("forward pass", lambda v: objective(v, 0)),
                    (f"reverse, checkpoint_every={c}", jax.grad(lambda v: objective(v, c)))):
        comp = jax.jit(f, compiler_options=jaxvs.compiler_options()).lower(x).compile()
        texts[name] = comp.as_text()
        counts[name] = arithmetic(texts[name])
    flags = os.environ.get("XLA_FLAGS", "") or "(none)"
    print(f"jaxvs {jaxvs.__version__}, jax {jax.__version__}, batch {b}, {n} steps, "
          f"XLA_FLAGS {flags}")
    base = counts["forward pass"]
    for name, k in counts.items():
        print(f"  {name:32s} {k:7d} arithmetic instructions  ({k / base:.2f} x forward)")
    parts = by_phase(texts[f"reverse, checkpoint_every={c}"])
    print("  the gradient's by part of the reverse pass:")
    for part in PARTS:
        k = parts.get(part, 0)
        print(f"    {part:30s} {k:7d}  ({k / base:.2f} x the forward program)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
