"""Fusion boundaries for XLA's CPU code (a speed device, not part of the model)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def materialize(values, t):
    """Identity that makes XLA compute ``values`` once and store them.

    XLA's CPU fusion copies shared elementwise subexpressions into every consuming fusion; a
    conditional is a fusion boundary, so its operands are computed once. The predicate
    depends only on the (unbatched) time so that ``vmap`` keeps the conditional.
    (``lax.optimization_barrier`` is no substitute: XLA's CPU fusion goes through it.)
    The closed loop uses five per evaluation and the rollout step one; each point trades a
    few extra kernels for less recomputation (measured in ``benchmarks/README.md``).
    """
    never = lambda v: jax.tree_util.tree_map(jnp.zeros_like, v)  # noqa: E731 (t >= 0 always)
    return lax.cond(t > -1.0, lambda v: v, never, values)
