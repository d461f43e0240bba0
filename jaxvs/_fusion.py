"""Fusion boundaries for XLA's CPU code (a speed device, not part of the model).

XLA's CPU fusion gives every output of a fusion its own kernel, and copies a shared
elementwise subexpression into each consuming kernel. A closed-loop step that is left to it
computes the trigonometry and the controller many times over. :func:`materialize` marks a
set of values that are computed together, in **one** kernel that writes them all, and read
by later kernels (``benchmarks/README.md``, "what was tried").

The kernel is a variadic ``reduce`` over a new leading axis of size 2 holding each value
twice, combined with ``max`` (``max(v, v) = v`` exactly, NaN included): XLA fuses the
producers of all the values into that one reduction, and a value shared by several of them is
computed once per element. Under ``vmap`` the batch axis goes after the size-2 axis, so the
batch stays the fastest-varying axis and the kernel vectorises over runs. Tangents (``jvp``,
and through them ``grad``) go through a conditional, which is linear and so transposes.

``FORM = "cond"`` selects the previous device for the values too (a ``lax.cond`` on the
time, whose operands XLA computes once and copies; the predicate depends only on the
unbatched time so that ``vmap`` keeps the conditional); it is kept for the benchmark's
comparison of the two forms.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import custom_batching, lax

FORM = "reduce"


def _lowest(dtype):
    """The identity of ``max`` for ``dtype``: -inf, the smallest integer, or False."""
    if dtype == jnp.bool_:
        return False
    if jnp.issubdtype(dtype, jnp.floating):
        return -jnp.inf
    return jnp.iinfo(dtype).min


def _twice_reduce(leaves):
    ops = [jnp.stack([a, a]) for a in leaves]
    inits = [jnp.array(_lowest(a.dtype), a.dtype) for a in leaves]
    comb = lambda xs, ys: tuple(x | y if x.dtype == jnp.bool_ else jnp.maximum(x, y)  # noqa: E731
                                for x, y in zip(xs, ys))
    return list(lax.reduce(ops, inits, comb, (0,)))


@custom_batching.custom_vmap
def _kernel(leaves):
    return _twice_reduce(leaves)


@_kernel.def_vmap
def _kernel_vmap(axis_size, in_batched, leaves):
    leaves = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)
              for a, b in zip(leaves, in_batched[0])]
    return _kernel(leaves), [True] * len(leaves)


def _cond_identity(values, t):
    never = lambda v: jax.tree_util.tree_map(jnp.zeros_like, v)  # noqa: E731 (t >= 0 always)
    return lax.cond(t > -1.0, lambda v: v, never, values)


@jax.custom_jvp
def _one_kernel(leaves, t):
    return _kernel(leaves)


@_one_kernel.defjvp
def _one_kernel_jvp(primals, tangents):
    leaves, t = primals
    # the tangents are computed once too: a conditional is linear, so it transposes (grad)
    return _one_kernel(leaves, t), _cond_identity(tangents[0], t)


def materialize(values, t):
    """Identity on the pytree ``values``: XLA computes all its leaves in one kernel and
    stores them. ``t`` is the (unbatched) time, used by ``FORM = "cond"`` only."""
    if FORM == "cond":
        return _cond_identity(values, t)
    leaves, treedef = jax.tree_util.tree_flatten(values)
    leaves = [jnp.asarray(a) for a in leaves]
    return jax.tree_util.tree_unflatten(treedef, _one_kernel(leaves, jnp.asarray(t)))


def compiler_options() -> dict:
    """XLA options for programs that run the closed loop: on a CPU, 512-bit vectors
    (``xla_cpu_prefer_vector_width``; XLA's default is 256), which vectorise the loop's
    kernels over 16 float32 runs (``benchmarks/README.md``); nothing elsewhere. Pass them to
    ``jax.jit(f, compiler_options=jaxvs.compiler_options())``; the tuner and ``jaxvs paper``
    do. At batch 4096 the results are bitwise those of the default width, but a batch of 8
    runs rounds differently from one of 16, so ``jaxvs.studies`` keeps the default width: its
    bitwise independence of chunk size and device count rests on batches of multiples of 8
    (``docs/bad_inputs.md``)."""
    return {"xla_cpu_prefer_vector_width": 512} if jax.default_backend() == "cpu" else {}
