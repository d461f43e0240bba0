"""Grids over gains and other scenario fields: a product (or one-at-a-time sweep, or a list
of points) of values of gains (``K``, ``Lambda[1]``, ``b0``, a user law's ``controller.Kd``,
``controller.Kp[0]``, ...) and of any other array leaf of the scenario
(``sensor.frame_rate``, ``sensor.latency``, ``actuator.tau_max[0]``, ...),
each point run on the nominal scenario or on the same Monte Carlo sample (common random
numbers). The axes are array leaves, so every point of a grid runs in the one compiled
program of the base scenario's static fields."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import numpy as np

from ..sim.batch import broadcast, take
from ..errors import ScenarioError, StudyError
from .axes import axis_targets, set_axis, split_entry
from ..sim.scenario import Scenario, scenario_to_dict, validate
from .uncertainty import UncertaintyModel
from .engine import StudyResult, check_chunk, constant_build, run_study
from .._checks import RUNS_MAX, is_integer
from ..sim.validation import check_read
from .monte_carlo import check_base, check_seed, may_draw_noise


MODES = ("product", "one_at_a_time", "zip")


def grid_points(axes: dict, mode="product", *, center=None, unique=False, base=None):
    """Grid points as ``{axis name: (n_points,)}``. ``mode="product"``: the cartesian
    product of all axes (C order, last axis fastest); ``"one_at_a_time"``: each axis swept
    alone (in the order of ``axes``), the others at their base value (NaN in the table), or
    at their value in ``center`` (``{axis name: value}``; e.g. the camera study's frame rates
    at zero latency, then its latencies at one frame rate); ``"zip"``: the axes are already
    the points (equal lengths; NaN: the base value). With ``unique`` a point that comes again
    is dropped (the first kept). Axis names as in
    :func:`jaxvs.studies.axes.parse_axis_name`, with the fields and sizes of the scenario
    ``base`` (the paper's without: ``plant.m[2]`` needs a three-link ``base``); with ``base``
    an axis on a field it never reads is refused
    (:func:`jaxvs.sim.validation.unread_fields`). Values are real numbers; at most
    :data:`jaxvs._checks.RUNS_MAX` points (a product or sweep)."""
    points = _grid_points(axes, mode, center, base)
    if not unique:
        return points
    rows = list(zip(*(v.tolist() for v in points.values())))
    keep = [i for i, r in enumerate(rows) if r not in rows[:i]]
    return {k: v[keep] for k, v in points.items()}


def _grid_points(axes, mode, center, base):
    if not isinstance(axes, Mapping) or not axes:
        raise StudyError(f"a grid needs at least one axis: axes must be a dict {{name: "
                         f"values}}, e.g. {{'K': [50.0, 100.0]}}, got {axes!r:.80}")
    if mode not in MODES:
        raise StudyError(f"mode must be one of {MODES}, got {mode!r}")
    owner, vals = {}, {}
    for name, values in axes.items():
        for t in axis_targets(name, base):
            if t in owner:
                raise StudyError(f"grid axes {owner[t]!r} and {name!r} set the same entry")
            owner[t] = name
        vals[name] = v = _axis_values(name, values)
        if v.size == 0:
            raise StudyError(f"grid axis {name!r} has an empty range")
        if not np.all(np.isfinite(v) | ((mode == "zip") & np.isnan(v))):
            raise StudyError(f"grid axis {name!r} has non-finite values: {v}")
    if base is not None:
        check_read(base, list(axes), "grid axis", StudyError)
    sizes = [v.size for v in vals.values()]
    total = math.prod(sizes) if mode == "product" else sum(sizes)
    if mode != "zip" and total > RUNS_MAX:
        count = " x ".join(map(str, sizes)) if mode == "product" else " + ".join(map(str, sizes))
        raise StudyError(f"the grid has {count} = {total} points: at most {RUNS_MAX} (the runs "
                         f"of one study)")
    if mode == "product":
        mesh = np.meshgrid(*vals.values(), indexing="ij")
        return {k: m.reshape(-1) for k, m in zip(vals, mesh)}
    if mode == "zip":
        sizes = {k: v.size for k, v in vals.items()}
        if len(set(sizes.values())) > 1:
            raise StudyError(f"mode 'zip' needs axes of equal length, got {sizes}")
        return vals
    n = sum(v.size for v in vals.values())
    out = {k: np.full(n, np.nan if center is None or k not in center else float(center[k]))
           for k in vals}
    start = 0
    for k, v in vals.items():
        out[k][start:start + v.size] = v
        start += v.size
    return out


def _axis_values(name, values):
    """The values of grid axis ``name`` as float64 (n,): real numbers (a sequence or an
    array, NumPy scalars too); a :class:`~jaxvs.StudyError` names the axis otherwise (a range text
    such as ``"1,2"`` goes through :func:`jaxvs.studies.axes.parse_range` first)."""
    hint = ("; a range text goes through jaxvs.studies.axes.parse_range first, e.g. "
            "parse_range('log:10:1000:5')" if isinstance(values, str) else "")
    try:
        raw = np.asarray(values)
        v = np.asarray(values, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raw = None
    if raw is None or raw.dtype.kind not in "iuf":
        raise StudyError(f"grid axis {name!r} must be real numbers (a sequence or array), got "
                         f"{type(values).__name__} {values!r:.80}{hint}")
    return v


@dataclasses.dataclass
class GainGrid:
    """A grid over gains and scenario fields, optionally crossed with a Monte Carlo sample of
    ``mc_runs`` scenarios at every point (the same samples at every point: common random
    numbers). Run ``r = p * runs_per_point + j`` is grid point ``p`` with sample ``j``.

    Every point (the base with the point's values) is validated on construction, so an
    invalid point (a frame rate whose period is not a whole number of control periods, an
    unstable filter, ...) is named before anything is compiled. An axis may not set a field
    the uncertainty model samples."""

    base: Scenario
    axes: dict
    mode: str = "product"
    model: UncertaintyModel | None = None
    mc_runs: int = 0
    seed: int = 0

    def __post_init__(self):
        check_base(self.base)
        check_seed(self.seed)
        if not is_integer(self.mc_runs):
            raise StudyError(f"mc_runs must be an integer >= 0, got {self.mc_runs!r}")
        self.points = grid_points(self.axes, self.mode, base=self.base)
        self.n_points = next(iter(self.points.values())).size
        if self.mc_runs > 0 and self.n_points * self.mc_runs > RUNS_MAX:
            raise StudyError(f"the grid's {self.n_points} points x mc_runs={self.mc_runs} = "
                             f"{self.n_points * self.mc_runs} runs: at most {RUNS_MAX} runs of "
                             f"one study")
        if self.mc_runs < 0 or (self.mc_runs > 0) != (self.model is not None):
            raise StudyError("give both an uncertainty model and mc_runs >= 1, or neither")
        if self.model is not None and not isinstance(self.model, UncertaintyModel):
            self.model = UncertaintyModel(self.model)
        if self.model is not None:
            self.model.check_shapes(self.base)
            sampled = self.model.targets(self.base)
            for name in self.axes:
                hit = [t for t in axis_targets(name, self.base) if t in sampled]
                if hit:
                    whole = split_entry(sampled[hit[0]])[1] is None
                    field = hit[0][0] + ("" if whole else f"[{hit[0][1]}]")
                    raise StudyError(f"grid axis {name!r} sets {field}, which the uncertainty "
                                     f"model samples: drop one of them")
        validate(self.base)
        self._validate_points()

    def _validate_points(self):
        """Every grid point (with the base's other fields) must be a valid scenario: one
        batched check, then, on failure, the first bad point by name."""
        p = np.arange(self.n_points)
        batch = self._apply(broadcast(self.base, self.n_points), p)
        try:
            validate(batch)
        except ScenarioError:
            for k in p:
                try:
                    validate(take(batch, k))
                except ScenarioError as exc:
                    point = {a: float(v[k]) for a, v in self.points.items()}
                    raise ScenarioError(f"grid point {k} {point}: {exc}") from exc
            raise

    @property
    def runs_per_point(self):
        return max(self.mc_runs, 1)

    @property
    def n_runs(self):
        return self.n_points * self.runs_per_point

    def _apply(self, batch, p):
        """``batch`` (runs of points ``p``) with every axis set to its point's value
        (NaN: the run keeps its value, as in one_at_a_time)."""
        for name, v in self.points.items():
            vals = v[p]
            keep = np.isnan(vals)
            if keep.all():
                continue
            batch = set_axis(batch, name, vals, keep)
        return batch

    @property
    def noisy(self) -> bool:
        """Whether runs may draw pixel noise: a point's ``sensor.pixel_noise`` axis value,
        or the base and model where no axis sets it (decided without building the runs)."""
        vals = self.points.get("sensor.pixel_noise")
        rest = may_draw_noise(self.base, self.model)
        if vals is None:
            return rest
        keep = np.isnan(vals)
        return bool(np.any(vals[~keep] > 0)) or bool(keep.any() and rest)

    def point_scenario(self, p: int) -> Scenario:
        """The base scenario with the values of grid point ``p`` (unbatched)."""
        return take(self._apply(broadcast(self.base, 1), np.array([int(p)])), 0)

    def build(self, indices):
        r = np.asarray(indices, np.int64).reshape(-1)
        p, j = np.divmod(r, self.runs_per_point)
        if self.model is None:
            batch = constant_build(self.base)(r)
        else:
            batch = self.model.sample(self.base, jax.random.PRNGKey(self.seed), j)
        return self._apply(batch, p)

    def config(self):
        return {"study": "gain_grid", "seed": int(self.seed), "mode": self.mode,
                "axes": {k: np.asarray(v, np.float64).tolist() for k, v in self.axes.items()},
                "mc_runs": int(self.mc_runs), "base": scenario_to_dict(self.base),
                "uncertainty": None if self.model is None else self.model.describe(self.base)}


def gain_grid(base: Scenario, axes: dict, *, mode="product", model=None, mc_runs=0, seed=0,
              chunk=256, out_dir=None, resume=False, overwrite=False, max_chunks=None,
              progress=True, executor=None) -> tuple[GainGrid, StudyResult]:
    """Run a grid over gains and scenario fields, optionally crossed with a Monte Carlo
    sample at every point.

    All points are validated before anything is compiled. The axes are array leaves, so the
    whole grid runs in one compiled program per chunk shape (the static fields, such as
    ``control_period`` and ``frame_buffer``, are the base's).

    Args:
      base: the nominal scenario (unbatched); fields not on an axis keep its values.
      axes: ``{name: values}``: gains (``"K"``, ``"Lambda[1]"``, ``"b0"``, the law's own
        ``"controller.Kd"``) or dotted scenario
        fields (``"sensor.frame_rate"``, ``"sensor.latency"``, ``"actuator.tau_max[0]"``;
        on a planar arm ``"plant.m[2]"``, ``"K[2]"``), with the fields and sizes of ``base``;
        see :func:`jaxvs.studies.axes.parse_axis_name`.
      mode: ``"product"`` (every combination), ``"one_at_a_time"`` (each axis alone) or
        ``"zip"`` (the axes, of equal length, are the points).
      model: uncertainty model of the per-point sample (None: the nominal scenario).
      mc_runs: Monte Carlo samples per point (0 with ``model=None``).
      seed: sample ``j`` draws from ``fold_in(PRNGKey(seed), j)`` at every point; pixel noise
        is keyed by run from ``seed + 1``.
      chunk, out_dir, resume, overwrite, max_chunks, progress, executor: the study's chunks,
        its folder, progress bar and executor, as for :func:`~jaxvs.studies.monte_carlo`.

    Returns:
      ``(GainGrid, StudyResult)``; run ``r = p * runs_per_point + j`` is point ``p``, sample
      ``j``.
    """
    check_chunk(chunk)
    grid = GainGrid(base, dict(axes), mode, model, mc_runs, seed)
    res = run_study(grid.build, grid.n_runs, chunk=chunk, config=grid.config(),
                    out_dir=out_dir, resume=resume, overwrite=overwrite,
                    max_chunks=max_chunks, noise_seed=seed + 1, noisy=grid.noisy,
                    progress=progress, desc="gain grid", executor=executor)
    return grid, res
