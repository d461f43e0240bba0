"""Figures for batched studies (:mod:`jaxvs.studies`). Each function returns a
``matplotlib.figure.Figure`` made without pyplot (no backend choice, no global figure list, so
nothing to close and importing this module changes nothing in matplotlib); save it with
:func:`jaxvs._io.savefig` (atomic). Trajectories of diverged runs are NaN after their failure
(docs/model.md §8.5); the plots draw what is finite."""

from __future__ import annotations

import numpy as np

from .._zone import zone_entered
from . import figure

LABELS = {"ise": "ISE ∫|e|² dt (px² s)", "max_err": "max |e| after transient (px)",
          "min_clearance": "min obstacle clearance |d| (m)", "max_tau": "max |τ_i| (N m)",
          "param_error": "final |θ̂ − θ| / |θ|", "effort": "effort ∫|τ|² dt (N² m² s)",
          "zone_penalty": "zone penalty (m² s)"}
ECDF_METRICS = ("ise", "max_err", "min_clearance", "max_tau", "param_error", "effort")


def _finite(a):
    """The finite entries of ``a`` as float64."""
    a = np.asarray(a, np.float64)
    return a[np.isfinite(a)]


def _vline(ax, value, **kwargs):
    """``ax.axvline(value)`` when ``value`` is a finite number (a diverged nominal run has
    NaN or inf metrics)."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return
    if np.isfinite(value):
        ax.axvline(value, **kwargs)


def metric_ecdfs(metrics, nominal=None, *, names=ECDF_METRICS, zone_margin=0.01):
    """Empirical CDFs of the metrics of the non-diverged runs (``metrics``: ``{name: (n,)}``),
    with the nominal run's value (dashed) and, for the clearance, the zone limit
    ``r - margin`` (red)."""
    ok = np.asarray(metrics["status"]) == 0
    ncol = (len(names) + 1) // 2
    fig = figure(figsize=(4 * ncol, 6.5), layout="constrained")
    axes = fig.subplots(2, ncol, squeeze=False)
    for ax, k in zip(axes.flat, names):
        v = np.sort(_finite(np.asarray(metrics[k], np.float64)[ok]))
        ax.step(v, np.arange(1, v.size + 1) / max(v.size, 1), where="post", color="C0")
        if nominal is not None:
            _vline(ax, nominal[k], color="k", ls="--", lw=1, label="nominal")
        if k == "min_clearance":
            _vline(ax, np.median(metrics["obstacle_r"]) - zone_margin, color="C3", lw=1,
                   label=f"r − {zone_margin:g} m")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        if k in ("ise", "effort", "max_tau") and v.size and v.min() > 0:
            ax.set_xscale("log")
        ax.set_xlabel(LABELS.get(k, k))
        ax.set_ylabel("fraction of runs")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.remove()
    n, nd = ok.size, int((~ok).sum())
    nz = int((zone_entered(metrics, zone_margin) & ok).sum())
    frac = lambda k: f"{k / n:.1%}" if n else "n/a"  # noqa: E731
    fig.suptitle(f"Monte Carlo: {n} runs, {nd} diverged ({frac(nd)}), "
                 f"{nz} entered the zone ({frac(nz)}); ECDFs over non-diverged runs")
    return fig


def metric_histograms(metrics, nominal=None, *, names=ECDF_METRICS, bins=40):
    """Histograms of the metrics of the non-diverged runs, nominal value dashed."""
    ok = np.asarray(metrics["status"]) == 0
    ncol = (len(names) + 1) // 2
    fig = figure(figsize=(4 * ncol, 6.5), layout="constrained")
    axes = fig.subplots(2, ncol, squeeze=False)
    for ax, k in zip(axes.flat, names):
        ax.hist(_finite(np.asarray(metrics[k], np.float64)[ok]), bins=bins, color="C0",
                alpha=0.8)
        if nominal is not None:
            _vline(ax, nominal[k], color="k", ls="--", lw=1)
        ax.set_xlabel(LABELS.get(k, k))
        ax.set_ylabel("runs")
    for ax in list(axes.flat)[len(names):]:
        ax.remove()
    return fig


def worst_runs_figure(nominal, worst, labels, obstacle=None):
    """End-effector paths (left) and image-error norms (right) of the worst runs over the
    nominal run. ``nominal``/``worst``: :class:`~jaxvs.Rollout` with NumPy leaves, a leading
    run axis (1 for the nominal); ``obstacle``: ``(center (2,), r)`` to draw the r-zone.
    (:func:`jaxvs.studies.worst_runs` picks the runs; this draws them.)"""
    from matplotlib.patches import Circle

    fig = figure(figsize=(12, 5), layout="constrained")
    ax_p, ax_e = fig.subplots(1, 2)
    ax_p.plot(*nominal.target[0].T, color="0.35", ls=(0, (4, 3)), lw=1, zorder=3,
              label="object path (nominal)")  # dashed, on top of the end-effector lines
    for j, lab in enumerate(labels):
        ax_p.plot(*worst.ee[j].T, lw=1, label=lab)
        ax_e.semilogy(worst.t[j], np.linalg.norm(worst.xi_err[j], axis=-1), lw=1, label=lab)
    ax_p.plot(*nominal.ee[0].T, color="k", lw=2, label="nominal")
    ax_e.semilogy(nominal.t[0], np.linalg.norm(nominal.xi_err[0], axis=-1), color="k", lw=2,
                  label="nominal")
    if obstacle is not None:
        c, r = obstacle
        ax_p.add_patch(Circle(c, r, color="C3", alpha=0.15, label="obstacle r-zone"))
        ax_p.plot(*c, "x", color="C3")
    ax_p.set_aspect("equal")
    ax_p.set_xlabel("x (m)")
    ax_p.set_ylabel("y (m)")
    ax_p.set_title("end-effector paths")
    ax_p.legend(fontsize=7, loc="best")
    ax_e.set_xlabel("t (s)")
    ax_e.set_ylabel("|e| (px)")
    ax_e.set_title("image error")
    ax_e.grid(alpha=0.3, which="both")
    return fig



def grid_heatmap(table, x, y, value="mean_ise", *, best=None, log=True):
    """Heatmap of ``table[value]`` over a 2-D product grid with axes ``x`` and ``y`` (column
    names of :func:`jaxvs.studies.grid_table`); points with any diverged run are hatched
    grey, points with a zone entry are marked ``z``, the best point with a star."""
    xs, ys = np.unique(table[x]), np.unique(table[y])
    Z = np.full((ys.size, xs.size), np.nan)
    bad = np.zeros_like(Z, bool)
    zone = np.zeros_like(Z, bool)
    for p in range(len(table[x])):
        i, j = np.searchsorted(ys, table[y][p]), np.searchsorted(xs, table[x][p])
        Z[i, j] = table[value][p]
        bad[i, j] = table["frac_diverged"][p] > 0
        zone[i, j] = table["frac_zone_entered"][p] > 0
    fig = figure(figsize=(7, 5.5), layout="constrained")
    ax = fig.subplots()
    data = np.log10(np.where(bad, np.nan, Z)) if log else np.where(bad, np.nan, Z)
    ax.set_facecolor("0.85")
    im = ax.imshow(data, origin="lower", aspect="auto", cmap="viridis",
                   extent=(-0.5, xs.size - 0.5, -0.5, ys.size - 0.5))
    fig.colorbar(im, ax=ax, label=("log10 " if log else "") + value)
    for i, j in zip(*np.nonzero(bad)):
        ax.text(j, i, "div", ha="center", va="center", fontsize=7, color="C3")
    for i, j in zip(*np.nonzero(zone & ~bad)):
        ax.text(j, i, "z", ha="center", va="center", fontsize=8, color="w")
    if best is not None:
        ax.plot(np.searchsorted(xs, best[x]), np.searchsorted(ys, best[y]), "*", ms=16,
                color="C1", mec="k", label="best")
        ax.legend(loc="upper right")
    ax.set_xticks(range(xs.size), [f"{v:.3g}" for v in xs], rotation=45)
    ax.set_yticks(range(ys.size), [f"{v:.3g}" for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(f"{value} per grid point (div: a run diverged; z: zone entered)")
    return fig


def grid_lines(table, axes, values=("mean_ise", "mean_max_err", "worst_min_clearance",
                                    "mean_max_tau")):
    """Line plots of grid metrics against each 1-D axis (one row per axis; for
    product grids the other axes are held at their smallest value). Points where a run
    diverged are shaded red."""
    fig = figure(figsize=(3.6 * len(values), 3 * len(axes)), layout="constrained")
    grid = fig.subplots(len(axes), len(values), squeeze=False)
    for row, a in zip(grid, axes):
        sel = ~np.isnan(np.asarray(table[a], np.float64))
        for other in axes:  # the other axes held at one value (or NaN: one-at-a-time)
            if other != a:
                vals = np.asarray(table[other], np.float64)
                low = _finite(vals).min() if _finite(vals).size else np.nan
                sel &= np.isnan(vals) | (vals == low)
        xv = np.asarray(table[a])[sel]
        order = np.argsort(xv)
        xv = xv[order]
        div = (np.asarray(table["frac_diverged"]) > 0)[sel][order]
        for ax, v in zip(row, values):
            ax.plot(xv, np.asarray(table[v])[sel][order], "o-", ms=3)
            for xd in xv[div]:
                ax.axvline(xd, color="C3", alpha=0.4, lw=3)
            ax.set_xscale("log" if xv.size and np.all(xv > 0) and xv.max() / xv.min() > 20
                          else "linear")
            ax.set_xlabel(a)
            ax.set_ylabel(v)
            ax.grid(alpha=0.3)
    return fig
