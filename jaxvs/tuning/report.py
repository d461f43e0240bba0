"""What a tuning run writes and prints (``sweeps/tune_gains.py``, ``sweeps/tune_realistic.py``):
the loss history, the gains as JSON, the held-out comparison of gain sets, the nominal runs
before and after.

The objective is :mod:`jaxvs.tuning.objective`'s (weighted ISE of the image error of
eq. (11), effort of the torque of eq. (15), r-zone penalty of eq. (1); docs/model.md §8), the
gains docs/model.md §4–§7's and a law's own leaves, as gain sets ``{dotted name: value}``
(:mod:`jaxvs.tuning.parametrization`) written under the names the user gave.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Mapping

import numpy as np

from ..model.controller import Gains
from ..sim import fields
from .parametrization import display, recorded_gains

HISTORY_FIELDS = "loss,n_masked,grad_norm,lr"


def _gain_set(gains):
    """A gain set from a gain set, a scenario (its recorded gains) or a
    :class:`~jaxvs.Gains` (the filters' gains)."""
    if isinstance(gains, Mapping):
        return dict(gains)
    if isinstance(gains, Gains):
        return {f"gains.{k}": v for k, v in dataclasses.asdict(gains).items()}
    return recorded_gains(gains)


def gains_json(gains, names=()) -> dict:
    """``{gain: value as nested lists}`` of a gain set (or of a scenario's recorded gains,
    :func:`~jaxvs.tuning.parametrization.recorded_gains`), keyed by the names given
    (``names``: the tuned gains' names as given; the others by their short name, ``"K"``,
    ``"b0"``, or dotted name): the form ``--gains`` files of ``sweeps/camera_study.py`` read
    (:func:`jaxvs.studies.axes.with_gains`)."""
    return {k: np.asarray(v, np.float64).tolist()
            for k, v in display(_gain_set(gains), names).items()}


def diagonals(gains, names) -> dict:
    """``{name: diagonal (list) or value}`` of the named gains of a gain set or a scenario
    (names as given, e.g. ``"K"``, ``"controller.Kd"``)."""
    if not isinstance(gains, Mapping) and not isinstance(gains, Gains):
        return {k: np.asarray(fields.diagonal(gains, k)).tolist() for k in names}
    gains = _gain_set(gains)
    out = {}
    for k in names:
        v = np.asarray(gains[fields.canonical(k)], np.float64)
        out[k] = (np.diagonal(v) if fields.is_diagonal(fields.canonical(k), v.shape)
                  else v).tolist()
    return out


def history_rows(history, lead="") -> list:
    """CSV rows ``{lead}iter,loss,n_masked,grad_norm,lr`` of a
    :class:`~jaxvs.tuning.TuneResult` ``.history`` (the header is ``HISTORY_FIELDS``
    after the lead's columns)."""
    h = history
    return [f"{lead}{i},{h['loss'][i]:.8g},{h['n_masked'][i]},{h['grad_norm'][i]:.6g},"
            f"{h['lr'][i]:.6g}" for i in range(len(h["loss"]))]


def progress_log(prefix="", quiet=False):
    """A :func:`~jaxvs.tuning.tune` callback printing ``{prefix}iter I  J = ...  masked = M``
    per iteration (through ``tqdm.write``, beside a progress bar); nothing with ``quiet``."""
    def log(i, val, info):
        if not quiet:
            from tqdm.auto import tqdm

            tqdm.write(f"{prefix}iter {i:3d}  J = {val:.5f}  masked = {int(info['n_masked'])}")
    return log


def na(v, spec):
    """``format(v, spec)``, or ``n/a`` (right-aligned) for a missing value (NaN: ``max_err``
    when the horizon is not longer than the transient)."""
    v = float(v)
    return format(v, spec) if np.isfinite(v) else format("n/a", f">{spec.split('.')[0]}")


def number(x):
    """A float, ``None`` when not finite (JSON)."""
    x = float(x)
    return x if math.isfinite(x) else None


def nominal_runs(base, gains: dict, *, duration, save_every):
    """``{name: Rollout}``: ``base`` over ``duration`` s with each gain set of ``gains``
    (``{name: gain set}``), trajectories every ``save_every`` steps (:func:`jaxvs.simulate`),
    and their metrics ``{name: {metric: float, "status": int}}``."""
    from ..sim import rollout
    from ..studies.axes import with_gains

    nominal = base.replace(duration=float(duration))
    runs = {k: rollout.simulate(with_gains(nominal, g), save_every=save_every)
            for k, g in gains.items()}
    metrics = {k: {f: float(getattr(r.metrics, f)) for f in rollout.METRIC_NAMES
                   if f not in ("status", "t_fail")} | {"status": int(r.metrics.status)}
               for k, r in runs.items()}
    return runs, metrics


def heldout_lines(heldout, *, seed, n, horizon) -> list:
    """The printed table of :func:`~jaxvs.tuning.evaluate` results ``{gain set: result}`` on
    the held-out plants."""
    lines = [f"\nheld-out plants (seed {seed}, n = {n}), horizon {horizon:g} s:",
             f"{'gains':>10} {'objective':>10} {'ise px2s':>10} {'effort':>10} "
             f"{'zone m2s':>10} {'max_err':>8} {'min_clr':>8} {'diverged':>8}"]
    for k, e in heldout.items():
        m = e["metrics"]
        lines.append(f"{k:>10} {e['objective']:10.4f} {m['ise']:10.2f} {m['effort']:10.1f} "
                     f"{m['zone_penalty']:10.3g} {na(m['max_err'], '8.3f')} "
                     f"{na(m['min_clearance'], '8.4f')} "
                     f"{e['n_diverged']:8d}")
    return lines


def write_tune_gains(out, *, config, objective, parametrization, result, grid, heldout,
                     training, gains, runs, nominal_metrics, plot_duration, docs=None,
                     info=None) -> list:
    """The files of ``sweeps/tune_gains.py`` in the folder ``out`` (figures also in
    ``docs``): ``loss_history.csv``, ``tuning_loss.png``, ``tuning_before_after.png``,
    ``tuned_gains.json`` (``{"tuned", "paper", "tuned_diagonals", "grid_best"}``) and
    ``summary.json`` (held-out and training objectives before and after, the gradient run,
    the grid baseline, the gains, the nominal runs; ``info`` as ``run_info``). ``result``:
    the :class:`~jaxvs.tuning.TuneResult`; ``grid``: :func:`~jaxvs.tuning.grid_search`'s
    result or ``None``; ``heldout``, ``training``: :func:`~jaxvs.tuning.evaluate` results
    ``{"paper", "tuned"[, "grid_best"]}``; ``gains``: the same keys' gain sets
    (:meth:`~jaxvs.tuning.GainParametrization.gain_set`);
    ``runs``, ``nominal_metrics``: :func:`nominal_runs`'s. Returns the lines to print."""
    from .._io import savefig, write_json, write_text
    from ..plots import tuning as tuning_plots

    out = Path(out)
    pz, h = parametrization, result.history
    write_text(out / "loss_history.csv",
               "\n".join([f"iter,{HISTORY_FIELDS}", *history_rows(h)]) + "\n")
    labels = {"paper": "paper gains", "tuned": "gradient-tuned", "grid_best": "grid best"}
    for folder in [out] + ([Path(docs)] if docs else []):
        savefig(tuning_plots.loss_figure(h, grid), folder / "tuning_loss.png", dpi=120)
        savefig(tuning_plots.before_after_figure({labels[k]: r for k, r in runs.items()}),
                folder / "tuning_before_after.png", dpi=120)
    tuned_json = {"tuned": gains_json(gains["tuned"], pz.names),
                  "paper": gains_json(gains["paper"], pz.names),
                  "tuned_diagonals": result.gains}
    if grid is not None:
        tuned_json["grid_best"] = gains_json(gains["grid_best"], pz.names)
    write_json(out / "tuned_gains.json", tuned_json)
    summary = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in config.items()},
        "objective": {"w_ise": objective.w_ise, "w_effort": objective.w_effort,
                      "w_zone": objective.w_zone, "horizon_s": objective.horizon,
                      "diverged_loss": objective.diverged_loss},
        "tuned_scalars": pz.size,
        "heldout": {"seed": config["heldout_seed"], "n": config["heldout"],
                    "objective_before": heldout["paper"]["objective"],
                    "objective_after": heldout["tuned"]["objective"],
                    "objective_grid_best": (heldout["grid_best"]["objective"]
                                            if grid is not None else None),
                    "details": heldout},
        "training": {"seed": config["seed"], "n": config["batch"],
                     "objective_before": training["paper"]["objective"],
                     "objective_after": training["tuned"]["objective"],
                     "objective_grid_best": (training["grid_best"]["objective"]
                                             if grid is not None else None)},
        "gradient": {"mode": result.mode, "n_simulations": result.n_simulations,
                     "best_iter": result.best_iter,
                     "loss": h["loss"], "n_masked": h["n_masked"],
                     "compile_s": result.compile_s, "run_s": result.run_s},
        "grid": (None if grid is None else
                 {k: grid[k] for k in ("counts", "tied", "n_points", "n_simulations",
                                       "objective", "run_s")}
                 | {"span": config["grid_span"]}),
        "gains": {"paper": pz.gains_dict(pz.init), "tuned": result.gains,
                  "grid_best": None if grid is None else grid["gains"]},
        "nominal": {"duration_s": plot_duration, **nominal_metrics},
        "run_info": info,
    }
    write_json(out / "summary.json", summary)
    before, after = heldout["paper"]["objective"], heldout["tuned"]["objective"]
    msg = (f"\nheld-out objective: paper {before:.4f} -> tuned {after:.4f} "
           f"({100 * (after - before) / before:+.1f} %)")
    if grid is not None:
        msg += f"; grid best {heldout['grid_best']['objective']:.4f}"
    return [msg, f"tuned gains: {result.gains}"]
