"""Fusion points for XLA's CPU code (a speed device, not part of the model).

Why: XLA's CPU fusion gives every output of a fusion its own kernel, and copies a shared
elementwise subexpression into each consuming kernel. A closed-loop step left to it computes
the trigonometry and the controller many times over (the ideal loop ran 2.85x slower, the
realistic preset 4x, a feature pattern 2.3x; ``docs/history/speed_work.md``).

What: :func:`materialize` marks a set of values that are computed together, in **one**
kernel that writes them all, and read by later kernels. The kernel is a variadic ``reduce``
over a new leading axis of size 2 holding each value twice, combined with ``max``
(``max(v, v) = v`` exactly, NaN included): XLA fuses the producers of all the values into
that one reduction, and a value shared by several of them is computed once per element. The
reduce is the lowering of a primitive, ``materialize_p``, that is the identity on its
operands: under ``vmap`` each operand keeps its own batch axis (the batch stays the
fastest-varying axis, and values that are the same for every run stay unbatched); being
linear, its tangent (``jvp``) and its transpose (``grad``) are the same one-kernel identity
on the tangents and cotangents. :func:`materialize_step` routes the tangents through a
conditional on the (unbatched) time instead, for the new state at the end of a step, whose
tangent kernel would otherwise hold the whole step's tangent update; its cotangents (reverse
mode) go through one kernel again (``cond_tangents_p`` below). The outputs carry the
name :data:`NAME`, for a remat policy that would store them (the rollout's stores none).

Deleting it: replace :func:`materialize` and :func:`materialize_step` by the identity; every
result stays the same to rounding (``tests/test_speed.py``), only slower.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.ad_checkpoint import checkpoint_name
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

NAME = "jaxvs_fusion"  # the name of the stored values, for remat policies


def _lowest(dtype):
    """The identity of ``max`` for ``dtype``: -inf, the smallest integer, or False."""
    if dtype == jnp.bool_:
        return False
    if jnp.issubdtype(dtype, jnp.floating):
        return -jnp.inf
    return jnp.iinfo(dtype).min


def _twice_reduce(*leaves):
    ops = [jnp.stack([a, a]) for a in leaves]
    inits = [jnp.array(_lowest(a.dtype), a.dtype) for a in leaves]
    comb = lambda xs, ys: tuple(x | y if x.dtype == jnp.bool_ else jnp.maximum(x, y)  # noqa: E731
                                for x, y in zip(xs, ys))
    return list(lax.reduce(ops, inits, comb, (0,)))


def _by_shape(*leaves):
    """One kernel per shape among ``leaves`` (a variadic reduce takes operands of one
    shape; under ``vmap`` the values that are the same for every run keep their own, smaller
    shape)."""
    out = list(leaves)
    groups = {}
    for i, a in enumerate(leaves):
        groups.setdefault(a.shape, []).append(i)
    for ix in groups.values():
        for i, y in zip(ix, _twice_reduce(*[leaves[i] for i in ix])):
            out[i] = y
    return out


# ``materialize_p``: the identity on any number of arrays, lowered to one multi-output kernel.
materialize_p = Primitive("jaxvs_materialize")
materialize_p.multiple_results = True
materialize_p.def_impl(lambda *xs: list(xs))
materialize_p.def_abstract_eval(lambda *avals: list(avals))
mlir.register_lowering(materialize_p, mlir.lower_fun(_by_shape, multiple_results=True))
batching.primitive_batchers[materialize_p] = lambda args, dims: (materialize_p.bind(*args), dims)


def bind_where(prim, xs, pick, *extra):
    """The multiple-result primitive ``prim`` bound on the entries ``x`` of ``xs`` with
    ``pick(x)`` (followed by the operands ``extra``); the others pass as they are."""
    idx = [i for i, x in enumerate(xs) if pick(x)]
    out = list(xs)
    for i, y in zip(idx, prim.bind(*[xs[i] for i in idx], *extra) if idx else []):
        out[i] = y
    return out


def bind_nonzero(prim, xs):
    """``prim`` bound on the non-zero (not symbolic-zero) entries of ``xs``; the zeros pass
    as they are (for linear primitives' rules)."""
    return bind_where(prim, xs, lambda x: type(x) is not ad.Zero)


def _jvp(primals, tangents):
    return materialize_p.bind(*primals), bind_nonzero(materialize_p, list(tangents))


def _transpose(cts, *args):
    return bind_nonzero(materialize_p, list(cts))


ad.primitive_jvps[materialize_p] = _jvp
ad.primitive_transposes[materialize_p] = _transpose


def _cond_identity(values, t):
    never = lambda v: jax.tree_util.tree_map(jnp.zeros_like, v)  # noqa: E731 (t >= 0 always)
    return lax.cond(t > -1.0, lambda v: v, never, values)


# ``cond_tangents_p``: the identity on tangents ``(*xs, t)`` -> ``xs``, linear in ``xs``.
# Forward mode lowers it to a conditional on the unbatched time ``t``, whose branch holds the
# tangent update. Its transpose is not the transposed conditional but one ``materialize_p``
# kernel on the cotangents: a conditional's operands are each computed by a kernel of their
# own, and in the step's reverse pass those kernels each recomputed what the cotangents of
# the state share (the checkpointed tuning gradient took 9-12 % longer that way;
# docs/performance.md, "Gradients").
cond_tangents_p = Primitive("jaxvs_cond_tangents")
cond_tangents_p.multiple_results = True
cond_tangents_p.def_impl(lambda *a: list(a[:-1]))
cond_tangents_p.def_abstract_eval(lambda *avals: list(avals[:-1]))
mlir.register_lowering(cond_tangents_p, mlir.lower_fun(
    lambda *a: list(_cond_identity(list(a[:-1]), a[-1])), multiple_results=True))


def _tangent(x):
    return type(x) is not ad.Zero and jnp.issubdtype(x.dtype, jnp.inexact)


def _bind_cond_tangents(xs, t):
    """``cond_tangents_p`` on the non-zero float entries of ``xs``; the others pass."""
    return bind_where(cond_tangents_p, xs, _tangent, t)


def _cond_tangents_batch(args, dims):
    *xs, t = args
    if dims[-1] is not None:  # a time per run (batched): one kernel, no conditional
        return materialize_p.bind(*xs), list(dims[:-1])
    return cond_tangents_p.bind(*xs, t), list(dims[:-1])


batching.primitive_batchers[cond_tangents_p] = _cond_tangents_batch
ad.primitive_jvps[cond_tangents_p] = lambda primals, tangents: (
    cond_tangents_p.bind(*primals), _bind_cond_tangents(list(tangents[:-1]), primals[-1]))
ad.primitive_transposes[cond_tangents_p] = lambda cts, *args: (
    bind_nonzero(materialize_p, list(cts)) + [None])


def materialize(values):
    """Identity on the pytree ``values``: XLA computes all its leaves in one kernel and
    stores them (module docstring)."""
    leaves, treedef = jax.tree_util.tree_flatten(values)
    out = materialize_p.bind(*[jnp.asarray(a) for a in leaves])
    return jax.tree_util.tree_unflatten(treedef, [checkpoint_name(a, NAME) for a in out])


def materialize_step(values, t):
    """:func:`materialize` whose tangents go through a conditional on the unbatched time
    ``t`` (s) instead of one kernel: for the new state at the end of a step, whose tangent
    kernel would hold the whole step's tangent update (``docs/history/speed_work.md``)."""
    leaves, treedef = jax.tree_util.tree_flatten(values)
    out = _cond_tangents([jnp.asarray(a) for a in leaves], jnp.asarray(t))
    return jax.tree_util.tree_unflatten(treedef, [checkpoint_name(a, NAME) for a in out])


@jax.custom_jvp
def _cond_tangents(leaves, t):
    return materialize_p.bind(*leaves)


@_cond_tangents.defjvp
def _cond_tangents_jvp(primals, tangents):
    leaves, t = primals
    return _cond_tangents(leaves, t), _bind_cond_tangents(list(tangents[0]), t)


def compiler_options() -> dict:
    """XLA options for programs that run the closed loop: on a CPU, 512-bit vectors
    (``xla_cpu_prefer_vector_width``; XLA's default is 256), which vectorise the loop's
    kernels over 16 float32 runs (``docs/history/speed_work.md``); nothing elsewhere. Pass them to
    ``jax.jit(f, compiler_options=jaxvs.compiler_options())``; the tuner and ``jaxvs paper``
    do. At batch 4096 the results are bitwise those of the default width, but a batch of 8
    runs rounds differently from one of 16, so ``jaxvs.studies`` keeps the default width: its
    bitwise independence of chunk size and device count rests on batches of multiples of 8
    (``docs/bad_inputs.md``)."""
    return {"xla_cpu_prefer_vector_width": 512} if jax.default_backend() == "cpu" else {}
