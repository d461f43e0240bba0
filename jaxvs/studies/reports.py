"""Reports of a study's runs: headline figures, per-run and per-point tables, CSV text.

Metrics are those of :class:`~jaxvs.studies.StudyResult` (``{name: (n_runs,)}``). Percentiles
are over the runs that did not fail (a failed run's metrics stop at its failure time);
failures are counted with their reasons and, given a :class:`~jaxvs.studies.Failures`, with
their classes (:mod:`jaxvs.studies.failures`).
"""

from __future__ import annotations

import warnings

import numpy as np

from ..rollout import METRIC_NAMES
from ..status import describe_status
from .failures import FAILURE_CLASSES

# Metrics whose percentiles the report gives (status and t_fail are reported as failures).
REPORT_METRICS = ("ise", "max_err", "min_clearance", "max_tau", "param_error", "effort",
                  "zone_penalty")
ZONE_MARGIN = 0.01  # m: a run "entered the zone" when min_clearance < obstacle.r - margin
PERCENTILES = (0, 1, 5, 25, 50, 75, 95, 99, 100)


def zone_entered(metrics, margin=ZONE_MARGIN):
    """Runs whose end effector went deeper than ``margin`` (m) into the obstacle's r-zone,
    ``min_clearance < obstacle.r - margin`` (bool (n,))."""
    return np.asarray(metrics["min_clearance"]) < np.asarray(metrics["obstacle_r"]) - margin


def summarize(metrics, *, zone_margin=ZONE_MARGIN, percentiles=PERCENTILES,
              failures=None) -> dict:
    """Headline figures of a set of runs (``metrics`` as in :class:`~jaxvs.studies.StudyResult`).

    Percentiles (and mean) of each metric are over the runs that did not fail; failures are
    reported as a fraction with their reasons, zone entry (:func:`zone_entered`) over the
    runs that did not fail. With ``failures`` (a :class:`~jaxvs.studies.Failures` of the
    same runs) also ``failure_classes`` ``{class: count}``, ``started_in_zone`` (runs that
    started in the r-zone, failed or not) and the headline ``n_controller_divergence`` /
    ``frac_controller_divergence`` (runs that still fail at ``dt / F``).
    """
    status = np.asarray(metrics["status"])
    ok = status == 0
    n = status.size
    zone = zone_entered(metrics, zone_margin) & ok
    reasons = {}
    for code, count in zip(*np.unique(status[~ok], return_counts=True)):
        reasons[describe_status(code)] = int(count)
    stats = {}
    for k in REPORT_METRICS:
        v = np.asarray(metrics[k], np.float64)[ok]
        v = v[np.isfinite(v)]  # max_err is NaN for a run that ends before its transient
        pct = zip(percentiles, np.percentile(v, percentiles)) if v.size else ()
        stats[k] = ({f"p{p:g}": float(x) for p, x in pct} | {"mean": float(v.mean())}
                    if v.size else None)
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
                "percentiles_over": "runs that did not diverge", "metrics": stats})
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


def worst_runs(metrics, k=5, by="ise"):
    """Indices (int (k,)) of the ``k`` worst runs: diverged ones first (earliest failure
    first), then by ``by`` (largest first; smallest first for ``min_clearance``)."""
    status = np.asarray(metrics["status"])
    v = np.asarray(metrics[by], np.float64)
    score = -v if by == "min_clearance" else v
    order = np.lexsort((-score, np.where(status != 0, np.asarray(metrics["t_fail"]), np.inf)))
    return order[:k]


def table_csv(columns: dict) -> str:
    """CSV text from ``{column: (n,) values}`` (numbers as ``repr``-exact floats)."""
    names = list(columns)
    cols = [np.asarray(columns[k]) for k in names]
    lines = [",".join(names)]
    for row in zip(*cols):
        lines.append(",".join(_fmt(x) for x in row))
    return "\n".join(lines) + "\n"


def _fmt(x):
    if isinstance(x, (np.integer, int, np.bool_, bool)):
        return str(int(x))
    if isinstance(x, (np.floating, float)):
        return repr(float(x))
    return str(x)


def runs_table(result, batch_fields=None, build=None, failures=None) -> dict:
    """Columns of a per-run table: run index, the values of the scenario fields in
    ``batch_fields`` (dotted names; components as ``name[i]``; needs ``build``), metrics,
    status text and, given ``failures``, the start clearance (m) and the failure class."""
    m = result.metrics
    cols = {"run": np.arange(result.n_runs)}
    if batch_fields:
        from ..uncertainty import get_field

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
    point's non-diverged runs (NaN when all diverged) and, given ``failures``, the number of
    the point's runs in each failure class and that started in the zone. Columns
    ``{name: (n_points,)}``."""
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
    """The grid point minimising ``{statistic}_{metric}`` among points where no run diverged
    and none entered the zone; ``None`` when no point qualifies. Returns a dict row."""
    col = table[f"{statistic}_{metric}"]
    eligible = (table["frac_diverged"] == 0) & (table["frac_zone_entered"] == 0)
    if not eligible.any():
        return None
    p = int(np.flatnonzero(eligible)[np.argmin(col[eligible])])
    return {k: (v[p].item() if hasattr(v[p], "item") else v[p]) for k, v in table.items()}
