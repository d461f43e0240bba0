"""The tuner's baseline: the best point of a log-spaced grid over the tuned gains, run as a
study (:func:`jaxvs.studies.run_study`: chunked, sharded over devices, with progress) on the
same batch and objective as :func:`~jaxvs.tuning.tune`."""

from __future__ import annotations

import math
import time

import jax.numpy as jnp
import numpy as np

from .._checks import is_finite_number, is_integer
from ..sim.batch import batch_size, take
from ..errors import TuningError
from ..sim import fields
from ..studies.engine import run_study
from .objective import Objective, batch_loss, is_groups, tuning_batch
from .parametrization import GainParametrization


def grid_counts(n_dims: int, budget: int):
    """Points per dimension, as even as possible, with product <= ``budget`` (>= 1 each)."""
    if n_dims < 1 or budget < 1:
        raise TuningError(f"grid needs n_dims >= 1 and budget >= 1, got {n_dims}, {budget}")
    k = max(1, int(math.floor(budget ** (1.0 / n_dims) + 1e-9)))
    counts = [k] * n_dims
    for d in range(n_dims):  # grow dimensions one at a time while the budget allows
        if math.prod(counts) // counts[d] * (counts[d] + 1) <= budget:
            counts[d] += 1
    return counts


def _grid_values(parametrization: GainParametrization, budget: int, span: float, tied: bool):
    """``(counts, values)``: points per axis and ``{name: (n_points, k)}`` the tuned values
    (``k`` = 1 for a shared gain, else its diagonal size) of every grid point."""
    axes = []  # (spec, entry of its diagonal or None for all, start values)
    start = {}
    for s in parametrization.specs:
        v0 = np.atleast_1d(np.asarray(s.forward(parametrization.init[s.name]), np.float64))
        start[s.name] = v0
        if tied:
            axes.append((s, None, v0))
        else:
            axes.extend((s, k, v0) for k in range(v0.size))
    counts = grid_counts(len(axes), budget)
    factors = [span ** ((2.0 * np.arange(c) + 1.0) / c - 1.0) for c in counts]
    mesh = np.stack([m.ravel() for m in np.meshgrid(*factors, indexing="ij")], -1)
    values = {name: np.repeat(v0[None], len(mesh), 0) for name, v0 in start.items()}
    for col, (s, k, v0) in enumerate(axes):
        if k is None:
            values[s.name] = v0[None] * mesh[:, col:col + 1]
        else:
            values[s.name][:, k] = v0[k] * mesh[:, col]
    for s in parametrization.specs:  # strictly inside the bounds
        lo = -np.inf if s.lower is None else s.lower * (1 + 1e-6)
        hi = np.inf if s.upper is None else s.upper * (1 - 1e-6)
        values[s.name] = np.clip(values[s.name], lo, hi)
    return counts, values


def grid_search(parametrization: GainParametrization, scenarios,
                objective: Objective | None = None, *, budget: int, span: float = 4.0,
                tied: bool = True, chunk: int = 256, progress: bool = True):
    """Best point of a log-spaced grid over the tuned gains of ``parametrization``.

    With ``p`` axes, axis ``j`` gets ``c_j = grid_counts(p, budget)[j]`` factors at the
    centres of ``c_j`` equal log-cells of ``[1/span, span]`` (``c = 1``: the starting value
    itself; ``c = 3``: ``span^(-2/3), 1, span^(2/3)``), clipped inside the bounds: at most
    ``budget`` points, each run on the whole batch (``budget × batch`` closed-loop runs,
    forward only). A run's objective is computed from its metrics (``ise``, ``effort``,
    ``zone_penalty``), a point's as :func:`~jaxvs.tuning.tune`'s batch objective, and, as
    there, without pixel noise.

    Args:
      parametrization: the tuned gains, their bounds and starting values.
      scenarios: the batch (as for :func:`~jaxvs.tuning.tune`).
      objective: weights and horizon; ``extra`` trajectory terms are not supported.
      budget: the most grid points.
      span: the grid covers ``[v / span, v * span]`` around each starting value ``v``.
      tied: one axis per tuned gain, a common factor on its whole diagonal (the grid a
        practitioner sweeps); ``False``: one axis per tuned scalar.
      chunk: runs per chunk of the study.
      progress: show a progress bar.

    Returns:
      A dict: ``params``/``gains`` of the best point, its batch ``objective``, ``counts``,
      ``tied``, ``n_points``, ``n_simulations``, ``run_s`` (compile included), the study's
      ``timings`` and ``all_objectives``.
    """
    objective = (objective or Objective()).check()
    if objective.extra:
        raise TuningError("grid_search computes each run's objective from its metrics (ise, "
                          "effort, zone_penalty); Objective.extra trajectory terms need the "
                          "rollout: evaluate them with tune/evaluate, or leave extra empty")
    if not (is_finite_number(span) and span > 1):
        raise TuningError(f"span must be a number > 1, got {span!r}")
    if not is_integer(budget) or budget < 1:
        raise TuningError(f"budget must be an integer >= 1, got {budget!r}")
    if is_groups(scenarios):
        raise TuningError("grid_search takes one batch (groups of batches with other static "
                          "fields: one grid_search per group)")
    batch = tuning_batch(scenarios, objective.horizon)
    n = batch_size(batch)
    counts, values = _grid_values(parametrization, budget, span, tied)
    n_points = len(next(iter(values.values())))

    def build(indices):  # run r = point p on batch run j
        p, j = np.divmod(np.asarray(indices, np.int64), n)
        sc = take(batch, j)
        for name, v in values.items():
            sc = fields.set_diagonal(sc, name, v[p])
        return sc.replace(sensor=sc.sensor.replace(
            pixel_noise=np.zeros_like(sc.sensor.pixel_noise)))

    t0 = time.perf_counter()
    res = run_study(build, n_points * n, chunk=chunk, progress=progress, desc="grid search")
    m = {k: np.asarray(res.metrics[k], np.float64) for k in ("ise", "effort", "zone_penalty")}
    J = sum(objective.metric_terms(m["ise"], m["effort"], m["zone_penalty"]).values())
    J = J.reshape(n_points, n)
    valid = (np.asarray(res.metrics["status"]).reshape(n_points, n) == 0) & np.isfinite(J)
    point_loss = batch_loss(objective, J, valid, xp=np)
    k = int(np.nanargmin(point_loss))
    dtype = next(iter(parametrization.init.values())).dtype
    best = {s.name: jnp.asarray(s.inverse(values[s.name][k]), dtype)
            for s in parametrization.specs}
    return {"params": best, "gains": parametrization.gains_dict(best),
            "objective": float(point_loss[k]), "counts": counts, "tied": tied,
            "n_points": int(n_points), "n_simulations": int(n_points * n),
            "run_s": time.perf_counter() - t0, "timings": res.timings,
            "all_objectives": point_loss.tolist()}
