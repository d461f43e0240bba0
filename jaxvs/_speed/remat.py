"""What a checkpointed step recomputes in the reverse pass (a speed device, not part of the
model).

:func:`remat` is ``jax.checkpoint`` of the closed loop's step for ``simulate(...,
checkpoint_every > 0)``: under reverse mode the step stores nothing but its carry and is
recomputed in the backward pass (the memory of a checkpointed gradient is then that of the
states between steps; ``jaxvs.sim.rollout`` says what storing more cost), except the values
marked with :func:`keep`, which it stores.

One value is kept: the step's ``ok`` mask (the run is alive and the new state passed its
checks; one boolean per run and step). The backward pass needs it in the cotangent of every
state component (the new state is selected where ``ok``), and recomputing it meant the
whole failure code (every component finite, the joint speeds, the Jacobian's determinant,
the field of view) inside each of those kernels: XLA copied it into all 19 of the two-link
loop's. Kept, the checkpointed tuning gradient's program has 17 % fewer arithmetic
operations and runs 13-21 % faster (batch 64 and 256; docs/performance.md, "Gradients"),
for one more byte per run and step in a segment's recomputation.

Deleting it: ``jax.checkpoint(step, prevent_cse=False)`` for :func:`remat` and the identity
for :func:`keep`; gradients stay the same to rounding (``tests/test_rollout.py``).
"""

from __future__ import annotations

import jax
from jax.ad_checkpoint import checkpoint_name

KEEP = "jaxvs_keep"  # the name of the values a rematerialised step stores


def keep(x):
    """``x``, stored by :func:`remat` instead of recomputed in the reverse pass."""
    return checkpoint_name(x, KEEP)


def remat(step):
    """``step`` rematerialised under reverse mode, but for the values marked :func:`keep`
    (module docstring)."""
    return jax.checkpoint(step, prevent_cse=False,
                          policy=jax.checkpoint_policies.save_only_these_names(KEEP))
