"""Gain grids: a product (or one-at-a-time sweep) of gain values, each point run on the
nominal scenario or on the same Monte Carlo sample (common random numbers)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..batching import broadcast, take
from ..errors import ScenarioError, StudyError
from ..gains import set_gain
from ..gains import targets as gain_targets
from ..scenario import Scenario, scenario_to_dict, validate
from ..uncertainty import UncertaintyModel
from .engine import StudyResult, check_chunk, constant_build, run_study


def grid_points(axes: dict, mode="product"):
    """Grid points as ``{axis name: (n_points,)}``. ``mode="product"``: the cartesian
    product of all axes (C order, last axis fastest); ``"one_at_a_time"``: each axis swept
    alone, the others at their base value (NaN in the table)."""
    if not axes:
        raise StudyError("a gain grid needs at least one axis")
    if mode not in ("product", "one_at_a_time"):
        raise StudyError(f"mode must be 'product' or 'one_at_a_time', got {mode!r}")
    owner = {}
    for name, vals in axes.items():
        for t in gain_targets(name):
            if t in owner:
                raise StudyError(f"gain axes {owner[t]!r} and {name!r} set the same entry")
            owner[t] = name
        v = np.asarray(vals, np.float64).reshape(-1)
        if v.size == 0:
            raise StudyError(f"gain axis {name!r} has an empty range")
        if not np.all(np.isfinite(v)):
            raise StudyError(f"gain axis {name!r} has non-finite values: {v}")
    vals = {k: np.asarray(v, np.float64).reshape(-1) for k, v in axes.items()}
    if mode == "product":
        mesh = np.meshgrid(*vals.values(), indexing="ij")
        return {k: m.reshape(-1) for k, m in zip(vals, mesh)}
    n = sum(v.size for v in vals.values())
    out = {k: np.full(n, np.nan) for k in vals}
    start = 0
    for k, v in vals.items():
        out[k][start:start + v.size] = v
        start += v.size
    return out


@dataclasses.dataclass
class GainGrid:
    """A gain grid, optionally crossed with a Monte Carlo sample of ``mc_runs`` scenarios at
    every point (the same samples at every point: common random numbers). Run
    ``r = p * runs_per_point + j`` is grid point ``p`` with sample ``j``."""

    base: Scenario
    axes: dict
    mode: str = "product"
    model: UncertaintyModel | None = None
    mc_runs: int = 0
    seed: int = 0

    def __post_init__(self):
        self.points = grid_points(self.axes, self.mode)
        self.n_points = next(iter(self.points.values())).size
        if self.mc_runs < 0 or (self.mc_runs > 0) != (self.model is not None):
            raise StudyError("give both an uncertainty model and mc_runs >= 1, or neither")
        if self.model is not None and not isinstance(self.model, UncertaintyModel):
            self.model = UncertaintyModel(dict(self.model))
        if self.model is not None:
            self.model.check_shapes(self.base)
        validate(self.base)
        # Every grid point (with the base's other fields) must be a valid scenario.
        for p in range(self.n_points):
            try:
                validate(self.base.replace(gains=self._gains(np.array([p]), one=True)))
            except ScenarioError as exc:
                point = {k: float(v[p]) for k, v in self.points.items()}
                raise ScenarioError(f"grid point {p} {point}: {exc}") from exc

    @property
    def runs_per_point(self):
        return max(self.mc_runs, 1)

    @property
    def n_runs(self):
        return self.n_points * self.runs_per_point

    def _gains(self, p, one=False):
        gains = broadcast(self.base.gains, p.size)
        for name, v in self.points.items():
            vals = v[p]
            keep = np.isnan(vals)  # one_at_a_time: other axes stay at the base value
            if keep.all():
                continue
            new = set_gain(gains, name, np.where(keep, 0.0, vals))
            gains = jax.tree_util.tree_map(
                lambda a, b: np.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                gains, new)
        return take(gains, 0) if one else gains

    def build(self, indices):
        r = np.asarray(indices, np.int64).reshape(-1)
        p, j = np.divmod(r, self.runs_per_point)
        if self.model is None:
            batch = constant_build(self.base)(r)
        else:
            batch = self.model.sample(self.base, jax.random.PRNGKey(self.seed), j)
        return batch.replace(gains=self._gains(p))

    def config(self):
        return {"study": "gain_grid", "seed": int(self.seed), "mode": self.mode,
                "axes": {k: np.asarray(v, np.float64).tolist() for k, v in self.axes.items()},
                "mc_runs": int(self.mc_runs), "base": scenario_to_dict(self.base),
                "uncertainty": None if self.model is None else self.model.describe()}


def gain_grid(base: Scenario, axes: dict, *, mode="product", model=None, mc_runs=0, seed=0,
              chunk=256, out_dir=None, resume=False, overwrite=False, max_chunks=None,
              progress=True) -> tuple[GainGrid, StudyResult]:
    """Run a gain grid, optionally crossed with a Monte Carlo sample at every point.

    All points are validated before anything is compiled.

    Args:
      base: the nominal scenario (unbatched); gains not on an axis keep its values.
      axes: ``{gain name: values}`` (names as in :func:`jaxvs.gains.parse_gain_name`).
      mode: ``"product"`` (every combination) or ``"one_at_a_time"`` (each axis alone).
      model: uncertainty model of the per-point sample (None: the nominal scenario).
      mc_runs: Monte Carlo samples per point (0 with ``model=None``).
      seed: sample ``j`` draws from ``fold_in(PRNGKey(seed), j)`` at every point; pixel noise
        is keyed by run from ``seed + 1``.
      chunk: runs per compiled call and per chunk file.
      out_dir: folder for the config and chunk files (None: keep nothing).
      resume: continue the study saved in ``out_dir``.
      overwrite: discard an earlier study's chunks in ``out_dir``.
      max_chunks: stop after this many new chunks.
      progress: show a progress bar.

    Returns:
      ``(GainGrid, StudyResult)``; run ``r = p * runs_per_point + j`` is point ``p``, sample
      ``j``.
    """
    check_chunk(chunk)
    grid = GainGrid(base, dict(axes), mode, model, mc_runs, seed)
    res = run_study(grid.build, grid.n_runs, chunk=chunk, config=grid.config(),
                    out_dir=out_dir, resume=resume, overwrite=overwrite,
                    max_chunks=max_chunks, noise_seed=seed + 1, progress=progress,
                    desc="gain grid")
    return grid, res
