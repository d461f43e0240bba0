"""Labelled results: a study's per-run results as an ``xarray.Dataset``, and its netCDF file.

xarray is an optional extra (``pip install -e '.[xarray]'``); it is imported here, when a
function of this module is called, never by ``import jaxvs``. Without it,
:func:`to_xarray` raises an ``ImportError`` that names the extra, and
:func:`write_results` writes nothing and says so in one line.

:func:`to_xarray` (also :meth:`StudyResult.to_xarray <jaxvs.studies.StudyResult.to_xarray>`)
lays the runs out by the study's structure:

* a Monte Carlo study (:func:`~jaxvs.studies.monte_carlo`): dimension ``run``; every
  sampled scalar, named as the uncertainty model names its dimensions
  (:meth:`~jaxvs.studies.uncertainty.UncertaintyModel.dimension_labels`: ``plant.m2``,
  ``q0[1]``, on a planar arm ``plant.m[2]``), is a coordinate along ``run``;
* a gain grid (:func:`~jaxvs.studies.gain_grid`) of mode ``"product"``: one dimension per
  axis, named as the axis (``Lambda``, ``K``, ``sensor.latency``), its values as the
  coordinate; mode ``"one_at_a_time"`` or ``"zip"``: dimension ``point``, every axis a
  coordinate along it (NaN where a point keeps the base's value). Crossed with a Monte
  Carlo sample (``mc_runs >= 1``), an extra last dimension ``sample``, the sampled scalars
  as coordinates along it (the same samples at every point); the study's run index is the
  coordinate ``run`` over all dimensions (run ``r = p * runs_per_point + j``);
* any other study of :func:`~jaxvs.studies.run_study`: dimension ``run`` alone.

Every metric of :attr:`StudyResult.metrics <jaxvs.studies.StudyResult>` is a variable (with
``long_name`` and ``units``), and so is ``reason`` (the status text of
:func:`jaxvs.describe_status`); ``status`` carries the CF attributes ``flag_masks`` and
``flag_meanings`` of :class:`jaxvs.Status`. Given the study's
:class:`~jaxvs.studies.Failures` (:func:`~jaxvs.studies.check_failures`), also
``failure_class`` (``"ok"`` or a class of :data:`~jaxvs.studies.FAILURE_CLASSES`),
``start_clearance``, ``started_in_zone`` and ``reach_margin``. The attributes are the study
kind, the study config as saved (``config``, a JSON string), ``n_runs``, the seed, the
versions of jaxvs, JAX and jaxlib, and for a grid ``grid_mode`` and ``mc_runs`` (not
``mode``: SciPy's netCDF writer keeps a file's attributes beside its own, and has a ``mode``).

The sampled values are not stored by a study: they are drawn again by the study's own
``build`` (keyed sampling, :mod:`jaxvs.studies.uncertainty`), so they are the very values the
runs used (those of ``runs.csv``). That needs the study object (the
:class:`~jaxvs.studies.MonteCarlo` or :class:`~jaxvs.studies.GainGrid` that
:func:`~jaxvs.studies.monte_carlo` and :func:`~jaxvs.studies.gain_grid` return), checked
against the result's config; a grid without a Monte Carlo sample needs none.

Files: :func:`write_results` writes ``results.nc``, netCDF 3 (64-bit offset) through xarray's
``scipy`` engine (SciPy is a dependency of jaxvs: a pure-Python writer, no HDF5 or netCDF C
library), atomically (a temporary file in the same folder, then a rename). netCDF 3 has no
64-bit integers: ``run`` and the other integer variables are stored as 32-bit integers
(xarray's conversion, exact below 2**31 runs). Open it with ``xarray.open_dataset(path)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import StudyError

EXTRA = "pip install -e '.[xarray]'"  # the optional extra of pyproject.toml
RESULTS_NC = "results.nc"
ENGINE = "scipy"  # netCDF 3 in pure Python (SciPy)

# long_name (short: plot labels), units and description of every metric (jaxvs.Metrics) and
# of the failure check's values.
VARIABLE_ATTRS = {
    "ise": ("ISE", "px^2 s", "integrated squared image error, integral of |e|^2 dt"),
    "effort": ("effort", "N^2 m^2 s", "control effort, integral of |tau|^2 dt"),
    "zone_penalty": ("zone penalty", "m^2 s", "integral of max(0, r - |d|)^2 dt"),
    "max_err": ("max error", "px", "max image error |e| over t >= transient (NaN: the run "
                "ended before the transient)"),
    "min_clearance": ("min clearance", "m", "min obstacle clearance |d|"),
    "max_tau": ("max torque", "N m", "max joint torque |tau_i|"),
    "param_error": ("parameter error", "1", "final |theta_hat - theta| / |theta|"),
    "t_fail": ("failure time", "s", "time of failure (inf: the run did not fail)"),
    "obstacle_r": ("zone radius", "m", "the obstacle's zone radius r"),
    "start_clearance": ("start clearance", "m", "distance of the start end effector from "
                        "the obstacle surface (below r: it started in the zone)"),
    "reach_margin": ("reach margin", "m", "arm reach minus the farthest point of the path "
                     "moved out of the zone, of a failed run (NaN: the run did not fail)"),
}


def available() -> bool:
    """Whether xarray can be imported (the ``xarray`` extra); imports it."""
    try:
        _xarray()
    except ImportError:
        return False
    return True


def _xarray():
    try:
        import xarray
    except ImportError as exc:
        raise ImportError(f"labelled results need xarray, an optional extra of jaxvs: {EXTRA} "
                          f"(or pip install xarray)") from exc
    return xarray


def _attrs(name):
    spec = VARIABLE_ATTRS.get(name)
    if spec is None:
        return {}
    return {"long_name": spec[0], "units": spec[1], "description": spec[2]}


def _status_attrs():
    from ..sim.status import Status

    return {"long_name": "failure bit mask (0: ok; jaxvs.Status, jaxvs.describe_status)",
            "flag_masks": np.array([int(s) for s in Status], np.int32),
            "flag_meanings": " ".join(s.name.lower() for s in Status)}


def _check_study(result, study):
    """``study`` must be the study of ``result``: its config is the result's (less what the
    engine adds: ``n_runs``, ``chunk``, ``numerics``)."""
    from .._io import _jsonable

    if not callable(getattr(study, "config", None)) or not callable(getattr(study, "build",
                                                                            None)):
        raise StudyError(f"study must be the study of this result (the MonteCarlo or GainGrid "
                         f"that monte_carlo() or gain_grid() returns), got "
                         f"{type(study).__name__}")
    mine = _jsonable(study.config())
    diff = sorted(k for k in set(mine) | {"study"} if mine.get(k) != result.config.get(k))
    if diff:
        raise StudyError(f"study is not the study of this result: its config differs in "
                         f"{diff}")


def _check_failures(result, failures):
    classes = np.asarray(getattr(failures, "classes", None))
    if classes.shape != (result.n_runs,):
        raise StudyError(f"failures must be the Failures of this result (check_failures(study, "
                         f"result)), one class per run ({result.n_runs}), got "
                         f"{type(failures).__name__} with classes of shape {classes.shape}")


def sampled_values(study, indices, block=4096) -> dict:
    """``{label: (len(indices),) float64}``: every sampled scalar of the runs ``indices`` of
    ``study`` (a :class:`~jaxvs.studies.MonteCarlo` or a :class:`~jaxvs.studies.GainGrid`
    with a model), drawn again by ``study.build`` (the study's own sampler: the values its
    runs used), under the uncertainty model's dimension labels (``plant.m2``, ``q0[1]``);
    ``block`` runs are built at a time."""
    from .axes import get_value

    model, base = study.model, study.base
    dims = model.dimensions(base)
    labels = model.dimension_labels(base)
    idx = np.asarray(indices, np.int64).reshape(-1)
    out = {label: np.empty(idx.size) for label in labels}
    for s in range(0, idx.size, block):
        batch = study.build(idx[s:s + block])
        for (name, ix), label in zip(dims, labels):
            v = np.asarray(get_value(batch, name), np.float64)
            out[label][s:s + block] = v[(slice(None), *ix)]
    return out


def _sampled_coords(study, indices, dim):
    from .._io import _jsonable

    described = study.model.describe(study.base)
    coords = {}
    for (name, _), (label, v) in zip(study.model.dimensions(study.base),
                                     sampled_values(study, indices).items()):
        attrs = {"sampled_field": name,
                 "distribution": json.dumps(_jsonable(described[name]), sort_keys=True)}
        coords[label] = (dim, v, attrs)
    return coords


def _grid_points(axes, mode):
    """``{axis: (n_points,)}`` of a grid's config (as :func:`jaxvs.studies.grid_points`
    without a centre: NaN where a one-at-a-time point keeps the base's value)."""
    vals = {k: np.asarray(v, np.float64).reshape(-1) for k, v in axes.items()}
    if mode == "zip":
        return vals
    n = sum(v.size for v in vals.values())
    out, start = {k: np.full(n, np.nan) for k in vals}, 0
    for k, v in vals.items():
        out[k][start:start + v.size] = v
        start += v.size
    return out


def _layout(result, study):
    """``(dims, shape, coords, attrs)`` of the study's runs (module docstring)."""
    cfg, n = result.config, result.n_runs
    kind = cfg.get("study")
    if kind == "gain_grid":
        axes, mode, mc_runs = cfg["axes"], cfg["mode"], int(cfg["mc_runs"])
        per = max(mc_runs, 1)
        if mode == "product":
            dims = tuple(axes)
            shape = tuple(len(v) for v in axes.values())
            coords = {k: (k, np.asarray(v, np.float64)) for k, v in axes.items()}
        else:
            points = _grid_points(axes, mode)
            dims, shape = ("point",), (n // per,)
            coords = {"point": np.arange(shape[0])}
            coords.update({k: ("point", v) for k, v in points.items()})
        if mc_runs:
            dims, shape = dims + ("sample",), shape + (per,)
            coords["sample"] = np.arange(per)
            if study is None:
                raise StudyError("to_xarray of a grid crossed with a Monte Carlo sample needs "
                                 "its study for the sampled values: result.to_xarray(grid), "
                                 "grid from gain_grid()")
            coords.update(_sampled_coords(study, np.arange(per), "sample"))
        if int(np.prod(shape)) != n:
            raise StudyError(f"the grid's config gives {int(np.prod(shape))} runs, the result "
                             f"has {n}")
        coords["run"] = (dims, np.arange(n).reshape(shape))
        return dims, shape, coords, {"grid_mode": mode, "mc_runs": mc_runs}
    coords = {"run": np.arange(n)}
    if kind == "monte_carlo":
        if study is None:
            raise StudyError("to_xarray of a Monte Carlo result needs its study for the sampled "
                             "values (drawn again by the study's own sampler): "
                             "result.to_xarray(mc), mc from monte_carlo()")
        coords.update(_sampled_coords(study, np.arange(n), "run"))
    return ("run",), (n,), coords, {}


def to_xarray(result, study=None, failures=None):
    """The runs of a complete study ``result`` (a :class:`~jaxvs.studies.StudyResult`) as an
    ``xarray.Dataset`` laid out by the study's structure (module docstring).

    Args:
      result: a complete :class:`~jaxvs.studies.StudyResult`.
      study: the study that made it (the :class:`~jaxvs.studies.MonteCarlo` or
        :class:`~jaxvs.studies.GainGrid` returned with it), whose ``build`` draws the sampled
        values again; checked against ``result.config``. Needed when the study samples (a
        Monte Carlo, a grid with ``mc_runs >= 1``).
      failures: the study's :class:`~jaxvs.studies.Failures`
        (:func:`~jaxvs.studies.check_failures`): adds ``failure_class``,
        ``start_clearance``, ``started_in_zone`` and ``reach_margin``.

    Raises:
      ImportError: xarray is not installed (the message names the extra).
      ~jaxvs.StudyError: an incomplete result, a study or failures of another study, a sampling
        study without its study.
    """
    xr = _xarray()
    if result.metrics is None:
        raise StudyError("to_xarray needs a complete study result (metrics is None: the study "
                         "stopped early; finish it with resume=True)")
    if study is not None:
        _check_study(result, study)
    if failures is not None:
        _check_failures(result, failures)
    dims, shape, coords, extra = _layout(result, study)

    from ..sim.status import describe_status

    status = np.asarray(result.metrics["status"])
    codes = np.unique(status)
    text = {int(c): describe_status(int(c)) for c in codes}
    per_run = {k: (np.asarray(v), _attrs(k)) for k, v in result.metrics.items()}
    per_run["status"] = (status, _status_attrs())
    per_run["reason"] = (np.array([text[int(c)] for c in status]),
                         {"long_name": "why the run failed (ok: it did not)"})
    if failures is not None:
        per_run["failure_class"] = (
            np.asarray(failures.classes, str),
            {"long_name": "failure class (jaxvs.studies.failures; ok: the run did not fail)",
             "step_check_factor": int(failures.factor)})
        per_run["start_clearance"] = (np.asarray(failures.start_clearance, np.float64),
                                      _attrs("start_clearance"))
        per_run["started_in_zone"] = (np.asarray(failures.started_in_zone, bool),
                                      {"long_name": "the run started inside the r-zone"})
        per_run["reach_margin"] = (np.asarray(failures.reach_margin, np.float64),
                                   _attrs("reach_margin"))
    data = {k: (dims, v.reshape(shape), a) for k, (v, a) in per_run.items()}
    return xr.Dataset(data, coords=coords, attrs=_dataset_attrs(result, extra))


def _dataset_attrs(result, extra):
    import jax

    from .._version import __version__
    from .._io import _version

    cfg = result.config
    attrs = {"title": f"jaxvs {cfg.get('study', 'study')} results",
             "study": str(cfg.get("study", "")), "n_runs": int(result.n_runs),
             "config": json.dumps(cfg, sort_keys=True),
             "jaxvs_version": __version__, "jax_version": jax.__version__,
             "jaxlib_version": _version("jaxlib") or "unknown",
             "source": "jaxvs.studies.labelled.to_xarray"}
    if isinstance(cfg.get("seed"), int):
        attrs["seed"] = cfg["seed"]
    attrs.update(extra)
    return attrs


def write_netcdf(ds, path) -> Path:
    """Write the dataset ``ds`` to ``path`` as netCDF 3 (xarray's ``scipy`` engine),
    atomically (a temporary file beside it, then a rename); returns the path."""
    from .._io import _atomic

    return _atomic(path, lambda fh: ds.to_netcdf(fh, engine=ENGINE), "wb")


def write_results(out, result, study=None, failures=None):
    """``out/results.nc`` (:func:`to_xarray`, :func:`write_netcdf`) when xarray is installed.
    Returns ``(file name, None)``, or without xarray ``(None, line to print)``: nothing is
    written and the line says how to get it."""
    if not available():
        return None, f"{RESULTS_NC} not written: xarray is not installed ({EXTRA})"
    write_netcdf(to_xarray(result, study, failures), Path(out) / RESULTS_NC)
    return RESULTS_NC, None
