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

from .._zone import ZONE_MARGIN, check_zone_margin, zone_entered  # noqa: F401 (public here)
from ..sim.rollout import METRIC_NAMES
from ..sim.status import describe_status
from .failures import FAILURE_CLASSES

# Metrics whose percentiles the report gives (status and t_fail are reported as failures).
REPORT_METRICS = ("ise", "max_err", "min_clearance", "max_tau", "param_error", "effort",
                  "zone_penalty")
PERCENTILES = (0, 1, 5, 25, 50, 75, 95, 99, 100)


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
    ``batch_fields`` (dotted names, or one entry as ``plant.m[2]``; components as
    ``name[i]``; needs ``build``), metrics,
    status text and, given ``failures``, the start clearance (m) and the failure class."""
    m = result.metrics
    cols = {"run": np.arange(result.n_runs)}
    if batch_fields:
        from .axes import get_value

        batch = build(np.arange(result.n_runs))
        for name in batch_fields:
            v = np.asarray(get_value(batch, name)).reshape(result.n_runs, -1)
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


# --- the files of a study's command (sweeps/monte_carlo.py, sweeps/gain_grid.py) ---------------

def step_check_record(failures, n_runs, dt):
    """``(record, line)``: the step check of a Monte Carlo study's failed runs for
    ``summary.json`` (``None`` without one) and its printed line (``""``)."""
    if not (failures.factor and failures.checked.size):
        return None, ""
    ok = int((np.asarray(failures.fine["status"]) == 0).sum())
    n_failed = int(failures.checked.size)
    rec = {"factor": failures.factor, "dt_fine": dt / failures.factor,
           "diverged_runs": n_failed, "ok_at_fine_step": ok,
           "frac_diverged_at_fine_step": (n_failed - ok) / n_runs}
    line = (f"step check: of the {plural(n_failed, 'run')} that failed at dt = {dt:g} s, "
            f"{ok} {'completes' if ok == 1 else 'complete'} without failure at "
            f"dt/{failures.factor}")
    return rec, line


def headline(summary, factor):
    """The divergence figure to quote: step-checked when a step check was made."""
    if factor:
        return {"frac_divergence": summary["frac_controller_divergence"],
                "what": f"controller divergence (still fails at dt/{factor})",
                "step_checked": True}
    return {"frac_divergence": summary["frac_diverged"],
            "what": "failed at dt (not step-checked)", "step_checked": False}


def plural(n, word, words=None):
    """``"1 run"``, ``"53 runs"``."""
    return f"{n} {word if n == 1 else (words or word + 's')}"


def study_info(result, *, command, t0, **timings):
    """``run_info`` of a study's summary: host and package facts
    (:func:`jaxvs._io.run_info`), the command, the study's timings with ``timings`` (s), the
    wall time since ``t0`` (``time.perf_counter()``), chunks loaded and run, and the chunk
    files set aside."""
    import time

    from .._io import run_info

    info = run_info()
    info["command"] = command
    info["timings"] = {**result.timings, **timings, "wall_s": time.perf_counter() - t0,
                       "chunks_loaded": result.chunks_loaded, "chunks_run": result.chunks_run}
    info["chunks_set_aside"] = result.set_aside
    return info


def _labelled(out, result, study, failures, lines) -> list:
    """``out/results.nc`` (:func:`jaxvs.studies.labelled.write_results`): ``["results.nc"]``,
    or ``[]`` and a line in ``lines`` when xarray is not installed."""
    from .labelled import write_results

    name, note = write_results(out, result, study, failures)
    if note:
        lines.append(note)
    return [name] if name else []


def write_monte_carlo(out, mc, result, failures, *, zone_margin=ZONE_MARGIN, worst=(),
                      traj_runs=(), nominal, trajs=None, plots=True, info=None,
                      model_text="") -> list:
    """The files of a Monte Carlo study (``sweeps/monte_carlo.py``) in the folder ``out``:
    ``summary.json`` (headline figures, failure classes, the step check, the nominal and the
    worst runs; ``info`` as ``run_info``), ``runs.csv`` (every run: the sampled values,
    metrics, failure reason, start clearance and class), ``percentiles.csv``,
    ``trajectories.npz`` (the nominal, the ``worst`` and ``traj_runs`` runs: ``trajs`` holds
    ``sorted(set(worst) | set(traj_runs))``), ``results.nc`` when xarray is installed (the
    labelled runs, :func:`jaxvs.studies.labelled.to_xarray`; else a line says so) and, with
    ``plots``, ``monte_carlo_ecdf.png``,
    ``monte_carlo_hist.png`` and ``monte_carlo_worst.png``. ``mc``, ``result``,
    ``failures``: the :class:`~jaxvs.studies.MonteCarlo`, its
    :class:`~jaxvs.studies.StudyResult` and :class:`~jaxvs.studies.Failures`; ``nominal``,
    ``trajs``: :func:`~jaxvs.studies.monte_carlo.replay`'s. Returns the lines to print."""
    import jax

    from .._io import savefig, write_json, write_npz, write_text
    from ..plots import studies as study_plots
    from ..sim.rollout import TRAJECTORY_FIELDS
    from ..sim.status import describe_status
    from pathlib import Path

    out = Path(out)
    base, m = mc.base, result.metrics
    summary = summarize(m, zone_margin=zone_margin, failures=failures)
    worst = [int(i) for i in worst]
    replayed = sorted(set(worst) | {int(i) for i in traj_runs})
    nominal_metrics = run_record(
        {k: np.asarray(getattr(nominal.metrics, k)) for k in METRIC_NAMES}, 0)
    check, check_line = step_check_record(failures, result.n_runs, base.dt)
    lines = [check_line] if check_line else []
    table = runs_table(result, sorted(mc.model.dists), mc.build, failures=failures)
    write_text(out / "runs.csv", table_csv(table))
    write_text(out / "percentiles.csv", table_csv(percentiles_table(summary)))
    files = ["summary.json", "runs.csv", "percentiles.csv", "study_config.json"]
    files += _labelled(out, result, mc, failures, lines)
    if trajs is not None:
        write_npz(out / "trajectories.npz", runs=np.asarray(replayed),
                  **{f"nominal_{k}": getattr(nominal, k)[0] for k in TRAJECTORY_FIELDS},
                  **{k: getattr(trajs, k) for k in TRAJECTORY_FIELDS})
        files.append("trajectories.npz")
    plot_nominal = {k: np.nan if v is None else v for k, v in nominal_metrics.items()}
    if plots:
        savefig(study_plots.metric_ecdfs(m, plot_nominal, zone_margin=zone_margin),
                out / "monte_carlo_ecdf.png", dpi=110)
        savefig(study_plots.metric_histograms(m, plot_nominal), out / "monte_carlo_hist.png",
                dpi=110)
        files += ["monte_carlo_ecdf.png", "monte_carlo_hist.png"]
        if len(worst):
            sel = [replayed.index(i) for i in worst]
            sub = jax.tree_util.tree_map(lambda a: a[np.asarray(sel)], trajs)
            labels = [f"run {i}: ISE {m['ise'][i]:.3g}" + (
                "" if m["status"][i] == 0 else
                f", {describe_status(m['status'][i])} at {m['t_fail'][i]:.3g} s "
                f"({failures.classes[i]})") for i in worst]
            fig = study_plots.worst_runs_figure(
                nominal, sub, labels,
                obstacle=(np.asarray(base.obstacle.center), float(base.obstacle.r)))
            savefig(fig, out / "monte_carlo_worst.png", dpi=110)
            files.append("monte_carlo_worst.png")
    head = headline(summary, failures.factor)
    write_json(out / "summary.json", {
        "study": "monte_carlo", "config": result.config, "uncertainty_model": model_text,
        "nominal": nominal_metrics, "headline": head, **summary, "step_check": check,
        "worst_rule": WORST_RULE,
        "worst_runs": [{"run": int(i), "failure_class": str(failures.classes[i]),
                        **run_record(m, i)} for i in worst],
        "files": files, "run_info": info})
    h = summary["metrics"]
    cls = summary["failure_classes"]
    lines.append(f"{plural(summary['n_runs'], 'run')}: {head['frac_divergence']:.2%} "
                 f"{head['what']}; failures by class "
                 + ", ".join(f"{k} {v}" for k, v in cls.items())
                 + f"; {summary['started_in_zone']} started in the zone; "
                 f"{summary['frac_zone_entered']:.2%} entered the zone")
    pct = lambda k, p, f: "n/a" if h[k] is None else format(h[k][p], f)  # noqa: E731
    lines.append(f"ISE p50 {pct('ise', 'p50', '.4g')} p95 {pct('ise', 'p95', '.4g')} px² s; "
                 f"max_err p95 {pct('max_err', 'p95', '.3g')} px"
                 + (" (runs not longer than the transient)"
                    if h["max_err"] is None and summary["n_ok"] else "") + f"; wrote {out}")
    return lines


def format_point(best, names):
    """``Lambda=79.6, K=398``; an axis a one-at-a-time point leaves alone is ``K=base``."""
    out = []
    for a in names:
        v = best[a]
        out.append(f"{a}=base" if v is None or (isinstance(v, float) and math.isnan(v))
                   else f"{a}={v:.4g}")
    return ", ".join(out)


def write_gain_grid(out, grid, result, failures, *, metric="ise", zone_margin=ZONE_MARGIN,
                    table=None, best=None, check=None, plots=True, info=None) -> list:
    """The files of a gain grid (``sweeps/gain_grid.py``) in the folder ``out``:
    ``summary.json`` (the best point under the stated criterion, headline figures, failure
    classes, the step check ``check`` of :func:`~jaxvs.studies.check_grid`; ``info`` as
    ``run_info``), ``points.csv`` (``table``, :func:`grid_table`), ``runs.csv`` (every run
    with its point, sample, axis values and failure class), ``results.nc`` when xarray is
    installed (the labelled runs, :func:`jaxvs.studies.labelled.to_xarray`: one dimension per
    axis of a product grid; else a line says so) and, with ``plots``,
    ``gain_grid_heatmap.png`` and ``gain_grid_heatmap_max_err.png`` (2-D product grids) or
    ``gain_grid_lines.png``. ``best``: :func:`best_point` of ``table`` by ``metric``.
    Returns the lines to print."""
    from pathlib import Path

    from .._io import savefig, write_json, write_text
    from ..plots import studies as study_plots

    out = Path(out)
    if table is None:
        table = grid_table(grid, result, zone_margin=zone_margin, failures=failures)
    dt = grid.base.dt
    criterion = (f"lowest mean {metric} over the point's runs among points with no "
                 f"diverged run and no zone entry (min clearance >= r - {zone_margin} m)")
    write_text(out / "points.csv", table_csv(table))
    runs = runs_table(result, failures=failures)
    p, j = np.divmod(runs["run"], grid.runs_per_point)
    runs = {"run": runs.pop("run"), "point": p, "sample": j,
            **{a: v[p] for a, v in grid.points.items()}, **runs}
    write_text(out / "runs.csv", table_csv(runs))
    files = ["summary.json", "points.csv", "runs.csv", "study_config.json"]
    names = list(grid.axes)
    if plots:
        if len(names) == 2 and grid.mode == "product":
            savefig(study_plots.grid_heatmap(table, names[0], names[1], f"mean_{metric}",
                                             best=best), out / "gain_grid_heatmap.png", dpi=110)
            savefig(study_plots.grid_heatmap(table, names[0], names[1], "worst_max_err",
                                             best=best), out / "gain_grid_heatmap_max_err.png",
                    dpi=110)
            files += ["gain_grid_heatmap.png", "gain_grid_heatmap_max_err.png"]
        else:
            savefig(study_plots.grid_lines(table, names), out / "gain_grid_lines.png", dpi=110)
            files.append("gain_grid_lines.png")
    lines = []
    files += _labelled(out, result, grid, failures, lines)
    if check is not None:
        if check["diverged_points"]:
            ok = check["diverged_points_ok_at_fine_step"]
            lines.append(f"step check: of the {plural(check['diverged_points'], 'point')} with "
                         f"a run that failed at dt = {dt:g} s, {ok} "
                         f"{'has' if ok == 1 else 'have'} no failed run at "
                         f"dt/{check['factor']} (integrator-limited)")
        if best is not None:
            fine = check["best_metric_fine"]
            lines.append(f"step check: best point mean {metric} {check['best_metric_dt']:.4g} "
                         f"at dt, {'n/a' if fine is None else format(fine, '.4g')} at "
                         f"dt/{check['factor']}")
    all_runs = summarize(result.metrics, zone_margin=zone_margin, failures=failures)
    write_json(out / "summary.json", {
        "study": "gain_grid", "config": result.config,
        "axes": {k: v for k, v in grid.axes.items()},
        "mode": grid.mode, "mc_runs_per_point": grid.mc_runs, "n_points": grid.n_points,
        "n_runs": grid.n_runs, "criterion": criterion, "best_point": best,
        "n_points_with_divergence": int((table["frac_diverged"] > 0).sum()),
        "n_points_with_zone_entry": int((table["frac_zone_entered"] > 0).sum()),
        "n_points_with_controller_divergence": int((table["n_controller_divergence"] > 0).sum()),
        "step_check": check,
        "failure_classes": all_runs["failure_classes"],
        "started_in_zone": all_runs["started_in_zone"],
        "all_runs": {k: all_runs[k] for k in ("frac_diverged", "frac_controller_divergence",
                                              "step_checked", "diverged_reasons",
                                              "frac_zone_entered", "metrics_unavailable")},
        "files": files, "run_info": info})
    n_div = int((table["frac_diverged"] > 0).sum())
    if best is None:
        lines.append(f"{plural(grid.n_points, 'point')}: no point meets the criterion "
                     f"({criterion}); wrote {out}")
    else:
        lines.append(f"{plural(grid.n_points, 'point')} x {plural(grid.runs_per_point, 'run')}; "
                     f"best ({format_point(best, names)}): mean {metric} "
                     f"{best['mean_' + metric]:.4g}; {plural(n_div, 'point')} with divergence; "
                     f"wrote {out}")
    return lines
