"""Batches in tiles, and per-run tangents for shared inputs (speed devices, not part of the
model).

Tiles. Why: under ``vmap`` on a CPU, a batch of thousands of runs streams every kernel's
per-run constants and intermediate values from memory at each step; cut into tiles of
:data:`TILE` runs that run one after the other, each over the whole horizon, a tile's values
stay in the core's cache through all its steps (the ideal loop, batch 4096: 1.6x faster;
``docs/history/speed_work.md``). What: :func:`tiled` wraps a per-run function ``f(sc, key)`` in
``jax.custom_batching.custom_vmap``: a batch larger than ``tile`` is padded (copies of its
first run) to whole tiles and mapped with ``lax.map`` over ``vmap`` of a tile; smaller
batches, other platforms and differentiation (its tangent rule is the plain batched
function) are unchanged. The tiles change no result bit (``tests/test_speed.py``).

Spread. Why: under ``vmap`` with a gain shared by every run, reverse mode would sum the
gain's cotangent over runs at every step inside the loop. What: :func:`spread`
(``bind(*xs, *refs)`` returns ``xs``) copies the unbatched ``xs`` to every run under
``vmap`` (the batch size read from any batched entry of ``xs`` or ``refs``); applied to the
differentiated inputs and their tangents, the tangents and cotangents are per run inside the
loop and the sum over runs is formed once, after it. Applied to the loop's initial carry, it
makes the carry per run (and with tangents) from the start, so that ``scan``'s batching and
``jvp`` rules reach their fixed point without tracing the step twice.

Deleting them: ``tiled(f, tile)`` can return ``f`` and ``spread(xs, refs)`` ``list(xs)``;
results stay the same (bitwise for the tiles), only slower.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend.core import Primitive
from jax.interpreters import ad, mlir
from jax.interpreters import batching

TILE = 512  # runs per tile on a CPU (docs/history/speed_work.md)


def _pad(leaves, size):
    """Every leaf's leading axis padded to ``size`` by repeating its first entry."""
    return [jnp.concatenate([a, jnp.repeat(a[:1], size - a.shape[0], 0)])
            if size > a.shape[0] else a for a in leaves]


def _first_n(*args, n):
    return list(args[:n])


_spread_p = Primitive("jaxvs_spread")
_spread_p.multiple_results = True
_spread_p.def_impl(_first_n)
_spread_p.def_abstract_eval(_first_n)
mlir.register_lowering(_spread_p, mlir.lower_fun(_first_n, multiple_results=True))


def _spread_batch(args, dims, n):
    size = next((a.shape[d] for a, d in zip(args, dims) if d is not None), None)
    if size is None:
        return list(args[:n]), list(dims[:n])
    out = [a if d is not None else jnp.broadcast_to(a, (size,) + a.shape)
           for a, d in zip(args[:n], dims[:n])]
    return out, [0 if d is None else d for d in dims[:n]]


def _spread_jvp(primals, tangents, n):
    refs = primals[n:]
    tans = [ad.instantiate_zeros(t) for t in tangents[:n]]
    return _spread_p.bind(*primals, n=n), _spread_p.bind(*tans, *refs, n=n)


def _spread_transpose(cts, *args, n):
    return [ad.instantiate_zeros(c) for c in cts] + [None] * (len(args) - n)


batching.primitive_batchers[_spread_p] = _spread_batch
ad.primitive_jvps[_spread_p] = _spread_jvp
ad.primitive_transposes[_spread_p] = _spread_transpose


def spread(xs, refs):
    """``xs`` (a list of arrays) unchanged; under ``vmap`` the unbatched ones are copied to
    every run of the batch that ``xs`` or ``refs`` carry (module docstring)."""
    return _spread_p.bind(*xs, *refs, n=len(xs)) if xs else []


def tiled(f, tile: int = TILE):
    """``f(sc, key)`` run in tiles of ``tile`` runs under ``vmap`` on a CPU, with per-run
    tangents of its differentiated inputs under ``jvp`` (module docstring)."""

    @jax.custom_batching.custom_vmap
    def run(sc, key):
        return f(sc, key)

    @run.def_vmap
    def run_batched(axis_size, in_batched, sc, key):
        leaves, treedef = jax.tree_util.tree_flatten((sc, key))
        flags = jax.tree_util.tree_leaves(in_batched)
        idx = [i for i, b in enumerate(flags) if b]

        def one(batched_leaves):
            full = list(leaves)
            for i, a in zip(idx, batched_leaves):
                full[i] = a
            return f(*jax.tree_util.tree_unflatten(treedef, full))

        blv = [leaves[i] for i in idx]
        if axis_size <= tile or jax.default_backend() != "cpu":
            out = jax.vmap(one)(blv)
        else:
            n_tiles = -(-axis_size // tile)
            parts = [a.reshape((n_tiles, tile) + a.shape[1:])
                     for a in _pad(blv, n_tiles * tile)]
            out = lax.map(jax.vmap(one), parts)
            out = jax.tree_util.tree_map(
                lambda a: a.reshape((n_tiles * tile,) + a.shape[2:])[:axis_size], out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_jvp
    def batchable(sc, key):
        return run(sc, key)

    def batchable_jvp(primals, tangents):
        # only the inputs with a tangent (the others are symbolic zeros) are differentiated
        leaves, treedef = jax.tree_util.tree_flatten(primals)
        tans = treedef.flatten_up_to(tangents)
        idx = [i for i, t in enumerate(tans)
               if not isinstance(t, jax.custom_derivatives.SymbolicZero)]

        def of_differentiated(*diff):
            full = list(leaves)
            for i, a in zip(idx, diff):
                full[i] = a
            return f(*jax.tree_util.tree_unflatten(treedef, full))

        d_prim, d_tan = [leaves[i] for i in idx], [tans[i] for i in idx]
        # the batch size is read from the numeric inputs; a batch of PRNG keys alone leaves the
        # gains shared (copying them there too measured no gain for forward mode)
        refs = [a for a in leaves if jnp.issubdtype(jnp.result_type(a), jnp.number)]
        return jax.jvp(of_differentiated, spread(d_prim, refs), spread(d_tan, refs))

    batchable.defjvp(batchable_jvp, symbolic_zeros=True)
    return batchable
