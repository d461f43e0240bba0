"""Reports of a study's runs: headline figures, per-run and per-point tables, CSV text.

Metrics are those of :class:`~jaxvs.studies.StudyResult` (``{name: (n_runs,)}``). Percentiles
are over the runs that did not fail (a failed run's metrics stop at its failure time) and
whose value is finite: ``max_err`` is NaN for a run that does not outlast the transient
(docs/model.md §8), and a metric with no finite value is reported as ``None`` (JSON null,
"n/a" in CSV and text), never as NaN percentiles. Failures are counted with their reasons
and, given a :class:`~jaxvs.studies.Failures`, with their classes
(:mod:`jaxvs.studies.failures`).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .._checks import is_finite_number
from ..errors import StudyError
from ..sim.rollout import METRIC_NAMES
from ..sim.status import describe_status
from .failures import FAILURE_CLASSES

# Metrics whose percentiles the report gives (status and t_fail are reported as failures).
REPORT_METRICS = ("ise", "max_err", "min_clearance", "max_tau", "param_error", "effort",
                  "zone_penalty")
ZONE_MARGIN = 0.01  # m: a run "entered the zone" when min_clearance < obstacle.r - margin
PERCENTILES = (0, 1, 5, 25, 50, 75, 95, 99, 100)


def check_zone_margin(margin):
    """Raise :class:`StudyError` unless ``margin`` is a finite number >= 0 (m)."""
    if not is_finite_number(margin) or margin < 0:
        raise StudyError(f"zone margin must be a finite number >= 0 (m), got {margin!r}")
    return float(margin)


def zone_entered(metrics, margin=ZONE_MARGIN):
    """Runs whose end effector went deeper than ``margin`` (m) into the obstacle's r-zone,
    ``min_clearance < obstacle.r - margin`` (bool (n,); False where the clearance is NaN)."""
    margin = check_zone_margin(margin)
    return np.asarray(metrics["min_clearance"]) < np.asarray(metrics["obstacle_r"]) - margin


def _stats(v, percentiles):
    """Percentiles, mean and count of the finite values of ``v`` (None when there are none)."""
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    return ({f"p{p:g}": float(x) for p, x in zip(percentiles, np.percentile(v, percentiles))}
            | {"mean": float(v.mean()), "n": int(v.size)})


def summarize(metrics, *, zone_margin=ZONE_MARGIN, percentiles=PERCENTILES,
              failures=None) -> dict:
    """Headline figures of a set of runs (``metrics`` as in :class:`~jaxvs.studies.StudyResult`).

    Percentiles, mean and count ``n`` of each metric are over the runs that did not fail and
    whose value is finite (``None`` when there is none: ``metrics_unavailable`` then says
    why); failures are reported as a fraction with their reasons, zone entry
    (:func:`zone_entered`) over the runs that did not fail. With ``failures`` (a
    :class:`~jaxvs.studies.Failures` of the same runs) also ``failure_classes``
    ``{class: count}``, ``started_in_zone`` (runs that started in the r-zone, failed or not)
    and the headline ``n_controller_divergence`` / ``frac_controller_divergence`` (runs that
    still fail at ``dt / F``).
    """
    zone_margin = check_zone_margin(zone_margin)
    status = np.asarray(metrics["status"])
    ok = status == 0
    n = status.size
    zone = zone_entered(metrics, zone_margin) & ok
    reasons = {}
    for code, count in zip(*np.unique(status[~ok], return_counts=True)):
        reasons[describe_status(code)] = int(count)
    stats, unavailable = {}, {}
    for k in REPORT_METRICS:
        stats[k] = _stats(np.asarray(metrics[k], np.float64)[ok], percentiles)
        if stats[k] is None:
            unavailable[k] = (f"no run completed ({n} failed)" if not ok.any() else
                              f"not finite in any of the {int(ok.sum())} completed runs"
                              + (" (max_err is taken over t >= transient: the runs do not "
                                 "outlast the transient)" if k == "max_err" else ""))
    out = {"n_runs": int(n), "n_ok": int(ok.sum()), "n_diverged": int(n - ok.sum()),
           "frac_diverged": float(1 - ok.mean()), "diverged_reasons": reasons}
    if failures is not None:
        counts = failures.counts()
        out.update({
            "n_controller_divergence": counts["controller_divergence"],
            "frac_controller_divergence": counts["controller_divergence"] / n,
            "step_checked": bool(failures.factor),
            "step_check_factor": int(failures.factor),
            "failure_classes": counts,
            "started_in_zone": int(np.sum(failures.started_in_zone))})
    out.update({"zone_margin_m": float(zone_margin), "n_zone_entered": int(zone.sum()),
                "frac_zone_entered": float(zone.mean()),
                "percentiles_over": "runs that did not diverge, finite values only (n)",
                "metrics": stats, "metrics_unavailable": unavailable})
    return out


def percentiles_table(summary: dict) -> dict:
    """Columns ``metric, p0, …, p100, mean`` from :func:`summarize`'s ``metrics`` (None where
    every run failed)."""
    stats = summary["metrics"]
    cols = {"metric": list(stats)}
    keys = next((list(v) for v in stats.values() if v), [])
    for key in keys:
        cols[key] = [None if v is None else v[key] for v in stats.values()]
    return cols


WORST_RULE = ("controller divergences (runs that still fail at dt/F) first, latest failure "
              "first, then completed runs by the metric, worst first; runs whose failure "
              "the step check puts on the step (step_limited), runs that started in the "
              "zone, unreachable tasks and unchecked failures are left out")


def worst_runs(metrics, k=5, by="ise", classes=None):
    """Indices (int (<= k,)) of the ``k`` worst runs.

    With ``classes`` (the failure classes of the runs, :class:`~jaxvs.studies.Failures`
    ``.classes``) the rule is :data:`WORST_RULE`: only ``controller_divergence`` and ``ok``
    runs are candidates (a step-limited run fails at t = 0 and shows nothing; at dt/F it
    runs fine), divergences first, the one that ran longest first (it shows the most of
    how it diverged), then completed runs by ``by`` (largest first; smallest first for
    ``min_clearance``; NaN last). Without ``classes``: every failed run first, earliest
    failure first, then the others by ``by``.
    """
    status = np.asarray(metrics["status"])
    v = np.asarray(metrics[by], np.float64)
    score = np.nan_to_num(-v if by == "min_clearance" else v, nan=-np.inf)
    t_fail = np.asarray(metrics["t_fail"], np.float64)
    if classes is None:
        order = np.lexsort((-score, np.where(status != 0, t_fail, np.inf)))
        return order[:k]
    classes = np.asarray(classes)
    div = classes == "controller_divergence"
    cand = np.flatnonzero(div | (classes == "ok"))
    # primary: divergences (0) before completed runs (1); then latest failure / worst score
    key2 = np.where(div, -t_fail, 0.0)[cand]
    order = cand[np.lexsort((-score[cand], key2, np.where(div[cand], 0, 1)))]
    return order[:k]


def run_record(metrics, i) -> dict:
    """One run's metrics as JSON values: floats, ``None`` for a value that is not finite
    (``t_fail`` of a run that did not fail, ``max_err`` of a run shorter than the transient),
    ``status`` as an int with its ``reason`` text."""
    out = {}
    for k in METRIC_NAMES:
        x = np.asarray(metrics[k])[i]
        if k == "status":
            out[k] = int(x)
            out["reason"] = describe_status(int(x))
        else:
            x = float(x)
            out[k] = x if math.isfinite(x) else None
    return out


def table_csv(columns: dict) -> str:
    """CSV text from ``{column: (n,) values}`` (numbers as ``repr``-exact floats)."""
    names = list(columns)
    cols = [np.asarray(columns[k]) for k in names]
    lines = [",".join(names)]
    for row in zip(*cols):
        lines.append(",".join(_fmt(x) for x in row))
    return "\n".join(lines) + "\n"


def _fmt(x):
    if x is None:
        return "n/a"
    if isinstance(x, (np.integer, int, np.bool_, bool)):
        return str(int(x))
    if isinstance(x, (np.floating, float)):
        return "n/a" if math.isnan(x) else repr(float(x))
    return str(x)


def runs_table(result, batch_fields=None, build=None, failures=None) -> dict:
    """Columns of a per-run table: run index, the values of the scenario fields in
    ``batch_fields`` (dotted names; components as ``name[i]``; needs ``build``), metrics,
    status text and, given ``failures``, the start clearance (m) and the failure class."""
    m = result.metrics
    cols = {"run": np.arange(result.n_runs)}
    if batch_fields:
        from .uncertainty import get_field

        batch = build(np.arange(result.n_runs))
        for name in batch_fields:
            v = np.asarray(get_field(batch, name)).reshape(result.n_runs, -1)
            for i in range(v.shape[1]):
                cols[name if v.shape[1] == 1 else f"{name}[{i}]"] = v[:, i]
    cols.update({k: m[k] for k in METRIC_NAMES})
    cols["reason"] = np.array([describe_status(s) for s in m["status"]])
    if failures is not None:
        cols["start_clearance"] = failures.start_clearance
        cols["failure_class"] = failures.classes
    return cols


def grid_table(grid, result, *, zone_margin=ZONE_MARGIN, failures=None) -> dict:
    """One row per point of a :class:`~jaxvs.studies.GainGrid`: axis values, run counts,
    fractions diverged / zone entered, per metric the mean and the worst value over the
    point's non-diverged runs with a finite value (NaN when there is none: all diverged, or
    ``max_err`` of runs shorter than the transient; "n/a" in CSV) and, given ``failures``,
    the number of the point's runs in each failure class and that started in the zone.
    Columns ``{name: (n_points,)}``."""
    zone_margin = check_zone_margin(zone_margin)
    m = result.metrics
    shape = (grid.n_points, grid.runs_per_point)
    status = m["status"].reshape(shape)
    ok = status == 0
    zone = (zone_entered(m, zone_margin).reshape(shape)) & ok
    cols = {"point": np.arange(grid.n_points), **grid.points,
            "n_runs": np.full(grid.n_points, grid.runs_per_point),
            "frac_diverged": 1.0 - ok.mean(1), "frac_zone_entered": zone.mean(1)}
    for k in REPORT_METRICS:
        v = np.where(ok, m[k].reshape(shape).astype(np.float64), np.nan)
        with warnings.catch_warnings():  # all-NaN rows (every run diverged) give NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            cols[f"mean_{k}"] = np.nanmean(v, 1)
            cols[f"worst_{k}"] = np.nanmin(v, 1) if k == "min_clearance" else np.nanmax(v, 1)
    reasons = [describe_status(int(np.bitwise_or.reduce(s))) for s in status]
    cols["reasons"] = np.array(reasons)
    if failures is not None:
        classes = failures.classes.reshape(shape)
        for c in FAILURE_CLASSES:
            cols[f"n_{c}"] = (classes == c).sum(1)
        cols["n_runs_started_in_zone"] = failures.started_in_zone.reshape(shape).sum(1)
    return cols


BEST_CRITERION = "lowest mean ISE among points with no diverged run and no zone entry"


def best_point(table: dict, metric="ise", statistic="mean"):
    """The grid point minimising ``{statistic}_{metric}`` among points where no run diverged,
    none entered the zone and the value is finite; ``None`` when no point qualifies. Returns
    a dict row (NaN entries, e.g. the axes a one-at-a-time point leaves at their base value,
    become ``None`` in JSON)."""
    col = np.asarray(table[f"{statistic}_{metric}"], np.float64)
    eligible = ((table["frac_diverged"] == 0) & (table["frac_zone_entered"] == 0)
                & np.isfinite(col))
    if not eligible.any():
        return None
    p = int(np.flatnonzero(eligible)[np.argmin(col[eligible])])
    return {k: (v[p].item() if hasattr(v[p], "item") else v[p]) for k, v in table.items()}
