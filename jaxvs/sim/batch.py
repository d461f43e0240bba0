"""Batched scenarios: one :class:`~jaxvs.Scenario` whose array leaves all carry a leading run
axis ``n`` (NumPy float64 on the host; :func:`jaxvs.simulate` casts to the scenario's dtype).

:func:`broadcast` gives every run the same values (a study's nominal run, the starting point of
a sample or a grid), :func:`stack` and :func:`concat` join runs, :func:`pad` fills a chunk to a
compiled size, :func:`take` picks runs, :func:`batch_scenarios` accepts any of a scenario, a
batch or a sequence, and :func:`validate_batch` names the first bad run.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import numpy as np

from ..errors import ScenarioError
from .scenario import Scenario, validate


def broadcast(tree, n: int):
    """``tree`` (a scenario, or any pytree of arrays such as :class:`~jaxvs.Gains`) with every
    array leaf copied to float64 with a leading axis ``n``."""
    return jax.tree_util.tree_map(
        lambda a: np.broadcast_to(np.asarray(a, np.float64), (n, *np.shape(a))).copy(), tree)


def batch_size(batch: Scenario) -> int:
    """Number of runs of a batched scenario."""
    return int(np.shape(batch.q0)[0])


def take(batch, idx):
    """Runs ``idx`` of a batch (an int drops the run axis; an index array keeps it)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], batch)


def stack(scenarios: Sequence[Scenario]) -> Scenario:
    """One batch from unbatched scenarios with equal static fields (``dt``, ``dtype``, ...)."""
    first = scenarios[0]
    for f in dataclasses.fields(first):
        if f.metadata.get("static"):
            vals = {getattr(s, f.name) for s in scenarios}
            if len(vals) > 1:
                raise ScenarioError(f"all scenarios of a batch must share {f.name}, got "
                                    f"{sorted(map(str, vals))}")
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x, np.float64) for x in a]),
                                  *scenarios)


def concat(*batches):
    """Batched scenarios joined along the run axis."""
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *batches)


def pad(batch, size: int, xp=np):
    """Every leaf's run axis padded to ``size`` by repeating run 0 (a valid scenario);
    ``xp`` is ``numpy`` (host arrays) or ``jax.numpy`` (inside a traced function)."""
    def pad_leaf(a):
        a = xp.asarray(a)
        extra = size - a.shape[0]
        return xp.concatenate([a, xp.repeat(a[:1], extra, 0)]) if extra else a
    return jax.tree_util.tree_map(pad_leaf, batch)


def batch_scenarios(scenarios, horizon=None) -> Scenario:
    """One validated batch from a scenario (unbatched: ``n = 1``), a batch (every leaf with
    the leading axis, as :meth:`~jaxvs.studies.uncertainty.UncertaintyModel.sample` makes) or a
    non-empty sequence of scenarios. ``horizon`` (s) replaces ``duration``. Raises
    :class:`~jaxvs.ScenarioError` naming the problem."""
    if isinstance(scenarios, Scenario):
        sc = scenarios
        if np.ndim(sc.q0) == 1:
            sc = broadcast(sc, 1)
    elif isinstance(scenarios, Sequence) and scenarios and all(
            isinstance(s, Scenario) for s in scenarios):
        sc = stack(scenarios)
    else:
        raise ScenarioError(f"scenarios must be a Scenario or a non-empty sequence of "
                            f"Scenarios, got {type(scenarios).__name__}")
    n = batch_size(sc)
    for leaf in jax.tree_util.tree_leaves(sc):
        if np.ndim(leaf) == 0 or np.shape(leaf)[0] != n:
            raise ScenarioError(f"a batched scenario needs a leading run axis of size {n} on "
                                f"every array leaf, got a leaf of shape {np.shape(leaf)}")
    if horizon is not None:
        sc = sc.replace(duration=float(horizon))
    validate(sc)
    if sc.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ScenarioError("dtype='float64' needs jax.config.update('jax_enable_x64', True)")
    return sc


def validate_batch(batch: Scenario, indices=None) -> Scenario:
    """:func:`jaxvs.validate` on a batch; on failure the message also names the first bad
    run (its index from ``indices``, default its position)."""
    try:
        return validate(batch)
    except ScenarioError as exc:
        n = batch_size(batch)
        ids = np.arange(n) if indices is None else np.asarray(indices)
        for j in range(n):
            try:
                validate(take(batch, j))
            except ScenarioError as exc1:
                raise ScenarioError(f"run {int(ids[j])}: {exc1}") from exc
        raise
