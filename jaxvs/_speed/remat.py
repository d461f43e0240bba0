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

:func:`segment` is the tuner's choice of ``checkpoint_every`` (``Objective.checkpoint_every =
None``, the default): one segment of the whole horizon when every step's carry fits
:data:`STORE_EVERY_STEP_MAX`, else segments of :data:`SEGMENT` steps. One segment stores each
step's carry (the state and the metrics, 108 bytes per run and step for the paper's loop in
float32) and rematerialises each step once; segments store only the carry at each segment's
start, at the price of recomputing every segment once more in the backward pass (a third
copy of the step's forward arithmetic in the program). Measured (the tuning objective's
gradient against its forward pass, timed in turn, 5 rounds, one process per case; 2-core
CPU, float32, 2026-12-25): the paper loop 6.87× → 5.65× a forward pass (batch 64, 2 s),
5.42× → 4.34× (batch 512, 0.5 s), 6.17× → 5.12× (batch 2 048, 0.5 s); the realistic preset
(a digital loop, batch 64, 1 s) 7.59× → 5.09×; three links (batch 64, 0.5 s) 4.93× → 4.33×;
and XLA compiles the gradient faster (9.3 → 8.3 s, 12.5 → 8.6 s, 18.9 → 17.2 s in those
runs). Deleting it: return :data:`SEGMENT`; gradients stay the same to rounding.
"""

from __future__ import annotations

import jax
from jax.ad_checkpoint import checkpoint_name

KEEP = "jaxvs_keep"  # the name of the values a rematerialised step stores
SEGMENT = 250  # steps per segment when every step's carry would not fit
STORE_EVERY_STEP_MAX = 256 * 2 ** 20  # bytes: the batch's carries of every step, at most


def keep(x):
    """``x``, stored by :func:`remat` instead of recomputed in the reverse pass."""
    return checkpoint_name(x, KEEP)


def remat(step):
    """``step`` rematerialised under reverse mode, but for the values marked :func:`keep`
    (module docstring)."""
    return jax.checkpoint(step, prevent_cse=False,
                          policy=jax.checkpoint_policies.save_only_these_names(KEEP))


def segment(ticks: int, carry_bytes: int) -> int:
    """``checkpoint_every`` for a reverse-mode gradient of a loop of ``ticks`` steps (plant
    steps, or control ticks) whose carry takes ``carry_bytes`` for the whole batch: ``ticks``
    (one segment: every step's carry stored) when ``ticks * carry_bytes`` is at most
    :data:`STORE_EVERY_STEP_MAX`, else :data:`SEGMENT` (module docstring)."""
    return int(ticks) if ticks * carry_bytes <= STORE_EVERY_STEP_MAX else SEGMENT
