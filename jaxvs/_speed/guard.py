"""A reverse-mode guard for the closed loop's right-hand sides (docs/model.md §8.5).

A run that fails (overflows) inside a step is frozen at its last good state: the step's new
state is not selected, so that the cotangent arriving at it is zero. Inside the step's
reverse pass that zero meets the infinite partial derivatives of the overflowing stage, and
``0 * inf`` is NaN: without a guard, one failed run made the gradient of a batch mean NaN,
where forward mode (whose tangents are selected away with the state) stays finite.

:func:`finite_cotangents` is the identity on values and on tangents; in reverse mode it
replaces the non-finite entries of the cotangents that pass through it by zero. Applied to
the inputs of each stage of the integrator, it drops exactly the contributions that
multiply a zero cotangent by an infinite partial derivative: a healthy run's cotangents are
finite and pass unchanged, and reverse mode agrees with forward mode for batches with failed
runs (``tests/test_rollout.py``).

The masked cotangents are also a fusion point (``jaxvs._speed.fusion``): one kernel computes
them all. They are the cotangents of a stage's inputs, which the reverse pass reads in
several kernels (the state's total cotangent and the previous stage's); without the fusion
point XLA copied their computation into each of those kernels: the checkpointed tuning
gradient's program had 14 % more arithmetic operations and took 9-23 % longer
(docs/performance.md, "Gradients"). Deleting that part: return the masked cotangents as
they are.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from .fusion import bind_nonzero, bind_where, materialize_p

_ident = lambda *xs: list(xs)  # noqa: E731

# identity; its transpose zeroes the non-finite entries of the cotangents
_pass_p = Primitive("jaxvs_finite_cotangents")
_pass_p.multiple_results = True
_pass_p.def_impl(_ident)
_pass_p.def_abstract_eval(_ident)
mlir.register_lowering(_pass_p, mlir.lower_fun(_ident, multiple_results=True))
batching.primitive_batchers[_pass_p] = lambda args, dims: (_pass_p.bind(*args), dims)


def _masked(c):
    if type(c) is ad.Zero or not jnp.issubdtype(c.dtype, jnp.inexact):
        return c
    return jnp.where(jnp.isfinite(c), c, jnp.zeros_like(c))


def _jvp(primals, tangents):
    # (the primal values themselves: no new residuals)
    return list(primals), bind_nonzero(_pass_p, list(tangents))


ad.primitive_jvps[_pass_p] = _jvp


def _transpose(cts, *args):
    # the masked cotangents in one kernel (``fusion.materialize_p``): they are the cotangents
    # of a stage's inputs, each read by several kernels of the reverse pass, which otherwise
    # each recomputed them (module docstring)
    return bind_nonzero(materialize_p, [_masked(c) for c in cts])


ad.primitive_transposes[_pass_p] = _transpose


def finite_cotangents(tree):
    """Identity on the pytree ``tree`` (values and tangents); under reverse mode, non-finite
    cotangents of its float leaves become zero (module docstring)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    out = bind_where(_pass_p, leaves,
                     lambda a: hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.inexact))
    return jax.tree_util.tree_unflatten(treedef, out)
