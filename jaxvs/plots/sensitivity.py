"""Figures of the sensitivity analysis (:mod:`jaxvs.analysis.sensitivity`,
``sweeps/sensitivity.py``): Sobol' indices with their bootstrap intervals, and the local
gradient ranking beside the total indices, one panel per metric (docs/model.md §8 names the
metrics). Each function returns a ``matplotlib.figure.Figure`` (:func:`jaxvs.plots.figure`);
save it with :func:`jaxvs._io.savefig`."""

from __future__ import annotations

import numpy as np

from . import figure

PLOT_METRICS = ("ise", "max_err", "min_clearance", "effort", "param_error", "failed",
                "log_ise", "log_max_err", "zone_penalty")


def _panels(n, labels):
    """A figure of ``n`` panels (up to 3 a row) sharing the quantity axis ``labels``."""
    ncol = min(3, max(1, n))
    nrow = max(1, -(-n // ncol))
    fig = figure(figsize=(5.2 * ncol, 0.22 * len(labels) * nrow + 1.2 * nrow),
                 layout="constrained")
    return fig, fig.subplots(nrow, ncol, squeeze=False, sharey=True)


def _finish(axes, n, labels):
    """Quantity names on the first column (top to bottom), unused panels hidden, the
    legend on the first panel."""
    for ax in axes[:, 0]:
        ax.set_yticks(np.arange(len(labels)), labels, fontsize=7)
        ax.invert_yaxis()
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    axes[0][0].legend(fontsize=7, loc="lower right")


def sobol_figure(idx, title, metrics=PLOT_METRICS):
    """Bars of S1 and ST per quantity with their intervals, one panel per metric
    (``idx``: :class:`~jaxvs.analysis.sensitivity.SobolIndices`)."""
    metrics = [m for m in metrics if m in idx.outputs]
    fig, axes = _panels(len(metrics), idx.inputs)
    y = np.arange(len(idx.inputs))
    for ax, m in zip(axes.flat, metrics):
        i = idx.outputs.index(m)
        for off, val, lo, hi, lab, col in (
                (-0.2, idx.first_order[i], idx.first_low[i], idx.first_high[i], "S1 (first order)",
                 "tab:blue"),
                (0.2, idx.total_order[i], idx.total_low[i], idx.total_high[i], "ST (total)",
                 "tab:orange")):
            err = np.abs(np.stack([val - lo, hi - val]))  # NaN (no interval): no bar
            ax.barh(y + off, val, height=0.4, color=col, label=lab,
                    xerr=np.nan_to_num(err), error_kw=dict(lw=0.8, capsize=1.5))
        ax.axvline(0, color="k", lw=0.5)
        ax.set_title(m)
        ax.set_xlabel("Sobol' index")
        ax.grid(axis="x", alpha=0.3)
    _finish(axes, len(metrics), idx.inputs)
    fig.suptitle(f"{title}: Sobol' indices, {idx.confidence:.0%} bootstrap intervals "
                 f"(n = {idx.n}, {idx.n_evaluations} runs)")
    return fig


def gradient_figure(loc, idx, title, metrics=PLOT_METRICS):
    """Share of the gradient importance (``loc``:
    :class:`~jaxvs.analysis.sensitivity.LocalSensitivities`) beside the share of the total
    Sobol' index (``idx``)."""
    metrics = [m for m in metrics if m.removeprefix("log_") in loc.metrics and m in idx.outputs]
    imp, imp_log = loc.importance(), loc.importance(log=True)
    fig, axes = _panels(len(metrics), loc.inputs)
    y = np.arange(len(loc.inputs))
    for ax, m in zip(axes.flat, metrics):
        g = (imp_log if m.startswith("log_") else imp)[loc.metrics.index(m.removeprefix("log_"))]
        st = np.clip(idx.total_order[idx.outputs.index(m)], 0, None)
        for off, v, lab, col in ((-0.2, g, "gradient  mean|dm/dx| std(x)", "tab:green"),
                                 (0.2, st, "Sobol' ST", "tab:orange")):
            tot = np.nansum(v)
            ax.barh(y + off, np.nan_to_num(v / tot) if tot > 0 else 0 * y, height=0.4,
                    color=col, label=lab)
        ax.set_title(m)
        ax.set_xlabel("share of the metric's total")
        ax.grid(axis="x", alpha=0.3)
    _finish(axes, len(metrics), loc.inputs)
    fig.suptitle(f"{title}: local (exact gradients, {int(loc.healthy.sum())} healthy of "
                 f"{loc.x.shape[0]} runs) against global ranking")
    return fig
